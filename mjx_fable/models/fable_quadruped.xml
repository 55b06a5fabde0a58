<!--
  Fable quadruped (Massi et al. 2019), primitives only.

  Numbers from the DTU NRP model 4_legs_model.sdf, as recorded in DESIGN.md:
  body 0.22 x 0.11 x 0.07 m, 0.87 kg (module bases lumped in); per leg one Fable module with
  two perpendicular hinges: joint 1 at (+-0.055, +-0.1445, 0), axis along the body's long axis (x),
  joint 2 0.0457 m further out, foot contact (1 cm box) 0.060 m beyond joint 2.
  Neck link 0.01 kg, top (leg) link 0.1 kg; total 1.31 kg.

  Decisions (docs/decisions.md gives the reasons):
  * Joint 1 is fixed at the legs-down angle (+90 deg) and baked into the geometry: each *_module
    body is the joint-1 frame *after* the rotation. mjx_fable.robot.load_model(fixed_joint_deg=...)
    re-orients these four bodies for other angles.
  * Joint 2 is the actuated hip. Its axis is written (0, -1, 0) on all four legs here (a positive angle
    swings the foot forward, +x); mjx_fable.robot.load_model sets each hip's axis from
    RobotConfig.hip_convention: "nrp" (default, the NRP model's mirrored right hips: positive swings the
    right feet backward) or "uniform". Compiling this file by hand gives the uniform convention.
  * Torque motors, ctrl range +-1.56 N m; hip damping 0.15 N m s/rad, Coulomb friction 0.1 N m
    (frictionloss; the SDF's 1.0 stalls the gaits), limits +-90 deg, reflected rotor inertia (armature)
    1e-3 kg m^2 (the SDF has none; docs/decisions.md says why it is kept).
  * Leg link as in the SDF: 0.1 kg with its centre of mass on the hip axis, 2.45e-4 kg m^2 about that
    axis (the body's y); RobotConfig.leg_inertial="offset" gives the earlier 3 cm offset instead.
  * What collides (only with the floor: contype 1 / conaffinity 2 on the robot, contype 2 / conaffinity 1
    on the floor) is set by RobotConfig.collision: by default mjx_fable.robot adds the NRP model's
    collision meshes as convex hulls (models/sdf_hulls.json) and turns the torso box's contact off; this
    file alone collides the feet and the torso box.
  The bodies are named by Table 1's labels (1 = lf, 2 = rf, 3 = lh, 4 = rh) at Table 1's sides;
  RobotConfig.leg_order moves them (default "sdf": where the NRP model's leg1..leg4 stand).
-->
<mujoco model="fable_quadruped">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.002" iterations="8" ls_iterations="8" integrator="Euler">
    <flag eulerdamp="enable"/>
  </option>

  <custom>
    <!-- MJX solves a fixed number of contacts, 4 per convex pair whether they touch or not; with the SDF's
         collision hulls (robot.collision=sdf_hulls: 13 convex meshes + 4 feet) that is 68, and the solver
         then costs 3x what the feet alone do. MJX keeps the 32 closest; native MuJoCo, which only makes the
         contacts that touch, made at most 14 in 24 random gaits x 30 s (fallen robots included), so the cap
         never binds in these rollouts (docs/physics.md, "Contact"). Native MuJoCo ignores this number. -->
    <numeric name="max_contact_points" data="32"/>
  </custom>

  <default>
    <geom contype="0" conaffinity="0" friction="1 0.005 0.0001" rgba="0.85 0.85 0.8 1"/>
    <default class="hip">
      <joint type="hinge" axis="0 -1 0" range="-90 90" damping="0.15" frictionloss="0.1" armature="0.001"/>
    </default>
    <default class="collide">
      <geom contype="1" conaffinity="2" condim="3" rgba="0.2 0.2 0.2 1"/>
    </default>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0 0 0.05" contype="2" conaffinity="1" condim="3" rgba="0.6 0.7 0.8 1"/>

    <body name="torso" pos="0 0 0.1107">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="0.87" diaginertia="0.00271 0.00312 0.00415"/>
      <geom name="torso" class="collide" type="box" size="0.11 0.055 0.035" rgba="0.9 0.5 0.1 1"/>
      <site name="imu" pos="0 0 0"/>

      <body name="lf_module" pos="0.055 0.1445 0">
        <inertial pos="0 0 -0.02285" mass="0.01" diaginertia="2e-6 2e-6 1e-6"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.0457" size="0.008"/>
        <body name="lf_leg" pos="0 0 -0.0457">
          <joint name="lf_hip" class="hip"/>
          <inertial pos="0 0 0" mass="0.1" diaginertia="1.28625e-4 2.45e-4 1.28625e-4"/>
          <geom type="box" pos="0 0 -0.03" size="0.0225 0.0225 0.025"/>
          <geom name="lf_foot" class="collide" type="box" pos="0 0 -0.06" size="0.005 0.005 0.005"/>
        </body>
      </body>

      <body name="rf_module" pos="0.055 -0.1445 0">
        <inertial pos="0 0 -0.02285" mass="0.01" diaginertia="2e-6 2e-6 1e-6"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.0457" size="0.008"/>
        <body name="rf_leg" pos="0 0 -0.0457">
          <joint name="rf_hip" class="hip"/>
          <inertial pos="0 0 0" mass="0.1" diaginertia="1.28625e-4 2.45e-4 1.28625e-4"/>
          <geom type="box" pos="0 0 -0.03" size="0.0225 0.0225 0.025"/>
          <geom name="rf_foot" class="collide" type="box" pos="0 0 -0.06" size="0.005 0.005 0.005"/>
        </body>
      </body>

      <body name="lh_module" pos="-0.055 0.1445 0">
        <inertial pos="0 0 -0.02285" mass="0.01" diaginertia="2e-6 2e-6 1e-6"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.0457" size="0.008"/>
        <body name="lh_leg" pos="0 0 -0.0457">
          <joint name="lh_hip" class="hip"/>
          <inertial pos="0 0 0" mass="0.1" diaginertia="1.28625e-4 2.45e-4 1.28625e-4"/>
          <geom type="box" pos="0 0 -0.03" size="0.0225 0.0225 0.025"/>
          <geom name="lh_foot" class="collide" type="box" pos="0 0 -0.06" size="0.005 0.005 0.005"/>
        </body>
      </body>

      <body name="rh_module" pos="-0.055 -0.1445 0">
        <inertial pos="0 0 -0.02285" mass="0.01" diaginertia="2e-6 2e-6 1e-6"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.0457" size="0.008"/>
        <body name="rh_leg" pos="0 0 -0.0457">
          <joint name="rh_hip" class="hip"/>
          <inertial pos="0 0 0" mass="0.1" diaginertia="1.28625e-4 2.45e-4 1.28625e-4"/>
          <geom type="box" pos="0 0 -0.03" size="0.0225 0.0225 0.025"/>
          <geom name="rh_foot" class="collide" type="box" pos="0 0 -0.06" size="0.005 0.005 0.005"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="lf_hip" joint="lf_hip" ctrlrange="-1.56 1.56" gear="1"/>
    <motor name="rf_hip" joint="rf_hip" ctrlrange="-1.56 1.56" gear="1"/>
    <motor name="lh_hip" joint="lh_hip" ctrlrange="-1.56 1.56" gear="1"/>
    <motor name="rh_hip" joint="rh_hip" ctrlrange="-1.56 1.56" gear="1"/>
  </actuator>

  <keyframe>
    <key name="stand" qpos="0 0 0.1107 1 0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
