"""Robot model facts (docs/decisions.md, "Robot") and variant construction."""

import json
from pathlib import Path

import jax
import mujoco
import numpy as np
import pytest

from mjx_fable import robot


@pytest.fixture(scope="module")
def model():
    return robot.load_model()


def test_masses_and_geometry_match_design(model):
    assert mujoco.mj_getTotalmass(model) == pytest.approx(1.31, abs=1e-9)
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    assert model.body_mass[torso] == pytest.approx(0.87)
    np.testing.assert_allclose(model.body_inertia[torso], [0.00271, 0.00312, 0.00415])
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    # Legs 1-4 where the NRP model's leg1..leg4 stand (robot.leg_order = "sdf", the default since issue 25).
    assert robot.RobotConfig().leg_order == "sdf"
    for leg, (sx, sy) in zip(robot.LEGS, [(1, -1), (1, 1), (-1, -1), (-1, 1)]):
        hip = d.xanchor[model.body_jntadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_leg")]]
        foot = d.geom_xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot")]
        np.testing.assert_allclose(hip, [sx * 0.055, sy * 0.1445, 0.1107 - 0.0457], atol=1e-9)
        np.testing.assert_allclose(foot, [sx * 0.055, sy * 0.1445, robot.FOOT_HALF], atol=1e-9)


def test_hips_are_torque_motors_with_paper_limits(model):
    assert model.nu == 4
    # The default actuator sums up to four 1.56 N m effort jobs (robot.actuator = gazebo_effort), and
    # MuJoCo's ctrlrange lets the sum through; one command is still clipped to 1.56 (tests/test_actuator.py).
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-4 * 1.56, 4 * 1.56]] * 4)
    idx = robot.robot_index(model)
    np.testing.assert_allclose(model.dof_damping[idx.hip_dof], 0.15)
    np.testing.assert_allclose(model.dof_frictionloss[idx.hip_dof], 0.1)
    np.testing.assert_allclose(idx.joint_high, np.pi / 2)  # radians, not degrees


def _foot_dx(m, hip_angles):
    """x displacement of each foot (world frame) when the hips are set to `hip_angles` from standing."""
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    idx = robot.robot_index(m)
    feet = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f) for f in robot.FEET]
    mujoco.mj_kinematics(m, d)
    x0 = d.geom_xpos[feet, 0].copy()
    d.qpos[idx.hip_qpos] = hip_angles
    mujoco.mj_kinematics(m, d)
    return d.geom_xpos[feet, 0] - x0


def test_nrp_convention_positive_hip_swings_the_plus_y_feet_forward_the_minus_y_feet_back(model):
    # docs/decisions.md "Hip sign": the NRP model's mirrored joint-2 axes. With the SDF's leg numbering (the
    # default) legs 1 and 3 stand on the -y side and swing back for a positive angle, 2 and 4 forward.
    assert robot.RobotConfig().hip_convention == "nrp"
    dx = _foot_dx(model, 0.3)
    assert np.all(dx[[1, 3]] > 0.01) and np.all(dx[[0, 2]] < -0.01), dx


def test_nrp_convention_positive_torque_accelerates_as_the_angle_says(model):
    # Actuator and encoder share the joint's sign: +torque on every hip makes its q grow, so the left feet
    # go forward and the right feet back (no sign is hidden between command and measurement).
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    idx = robot.robot_index(model)
    d.ctrl[:] = 0.5
    mujoco.mj_forward(model, d)
    assert np.all(d.qacc[idx.hip_dof] > 0)


def test_table1_initial_offsets_stand_with_every_foot_swung_the_same_way(model):
    # Table 1's initial offsets legs 1-4 -20.8, +18.53, -17.96, +52.72 deg: one posture in the NRP
    # convention (every foot ahead of its hip with the SDF's numbering, every foot behind with Table 1's
    # names' sides: the same posture turned about), a scissor stance in the uniform one.
    offsets = np.radians([-20.8, 18.53, -17.96, 52.72])
    dx = _foot_dx(model, offsets)
    assert np.all(dx > 0.015), dx  # 0.06 m * sin(18 deg) = 0.0185 m at the smallest
    table1 = robot.load_model(robot.RobotConfig(leg_order="table1"))
    assert np.all(_foot_dx(table1, offsets) < -0.015)
    uniform = robot.load_model(robot.RobotConfig(hip_convention="uniform", leg_order="table1"))
    dx_u = _foot_dx(uniform, offsets)
    assert np.all(dx_u[[0, 2]] < -0.015) and np.all(dx_u[[1, 3]] > 0.015), dx_u


def test_uniform_convention_swings_every_foot_forward():
    m = robot.load_model(robot.RobotConfig(hip_convention="uniform"))
    assert np.all(_foot_dx(m, 0.3) > 0.01)
    with pytest.raises(ValueError, match="robot.hip_convention"):
        robot.RobotConfig(hip_convention="mirrored")


def _leg_inertia_about_hip(m):
    """Joint-space inertia of each hip (kg m^2) at the standing keyframe, armature excluded."""
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    idx = robot.robot_index(m)
    return np.diag(full)[idx.hip_dof] - m.dof_armature[idx.hip_dof]


def test_leg_inertial_sdf_default_on_the_hip_axis_and_offset_option(model):
    # Default "sdf" (4_legs_model.sdf): CoM on the hip axis, izz 2.45e-4 about that axis. The hip axis is
    # the leg body's y in MuJoCo, and the CoM sits at the joint, so the whole 2.45e-4 is the y entry (no
    # parallel-axis term) and is what the joint feels. (Default since issue 12, docs/decisions.md.)
    assert robot.RobotConfig().leg_inertial == "sdf"
    for leg in robot.LEGS:
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_leg")
        j = model.body_jntadr[b]
        np.testing.assert_allclose(model.body_ipos[b], model.jnt_pos[j], atol=1e-12)  # CoM at the joint anchor
        np.testing.assert_allclose(np.abs(model.jnt_axis[j]), [0.0, 1.0, 0.0])
        np.testing.assert_allclose(model.body_inertia[b][1], 2.45e-4, rtol=1e-9)
        assert model.body_mass[b] == pytest.approx(0.1)
    np.testing.assert_allclose(_leg_inertia_about_hip(model), 2.45e-4, rtol=1e-9)
    # "offset": 0.1 kg, CoM 3 cm below the hip, 4.7e-5 + 0.1 * 0.03^2 = 1.37e-4 kg m^2 about it.
    m = robot.load_model(robot.RobotConfig(leg_inertial="offset"))
    np.testing.assert_allclose(_leg_inertia_about_hip(m), 1.37e-4, rtol=1e-9)
    assert mujoco.mj_getTotalmass(m) == pytest.approx(1.31, abs=1e-9)
    with pytest.raises(ValueError, match="robot.leg_inertial"):
        robot.RobotConfig(leg_inertial="urdf")


def test_fixed_joint_angle_option_turns_the_legs_out():
    m = robot.load_model(robot.RobotConfig(fixed_joint_deg=30.0))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_kinematics(m, d)
    lf = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "lf_foot")]
    rf = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "rf_foot")]
    out = robot.LEG_LENGTH * np.cos(np.radians(30.0))
    # leg 1 (lf_*) on the SDF's -y side, leg 2 on +y: each turns out on its own side
    assert lf[1] == pytest.approx(-0.1445 - out, abs=1e-9) and rf[1] == pytest.approx(0.1445 + out, abs=1e-9)
    assert lf[2] == pytest.approx(robot.FOOT_HALF, abs=1e-9)  # standing height follows the angle
    with pytest.raises(ValueError, match="robot.fixed_joint_deg"):
        robot.RobotConfig(fixed_joint_deg=120.0)


def test_grid_is_robot_major_and_random_robots_in_paper_ranges():
    damping, noise = robot.random_robots(jax.random.key(0), 15)
    assert damping.shape == noise.shape == (15,)
    assert float(damping.min()) >= 0.08 and float(damping.max()) <= 0.25
    assert float(noise.min()) >= 0.0 and float(noise.max()) <= 0.10
    g = robot.grid(damping, noise, [0.3, 0.5, 0.95])
    assert g.hip_damping.shape == (45,) and g.friction_values.shape == (45, 1)
    np.testing.assert_allclose(g.hip_damping[3:6], damping[1])
    np.testing.assert_allclose(g.friction_values[3:6, 0], [0.3, 0.5, 0.95])
    with pytest.raises(ValueError, match="differ in shape"):
        robot.grid([0.1, 0.2], [0.0], [1.0])


def test_missing_model_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="robot model not found"):
        robot.load_model(path=tmp_path / "nope.xml")


def test_leg_order_sdf_puts_each_leg_where_the_nrp_model_has_it():
    # 4_legs_model.sdf: leg1 (0.055, -0.1445), leg2 (0.055, 0.1445), leg3 (-0.055, -0.1445), leg4 (-0.055,
    # 0.1445); with joint 1 at +90 deg its joint-2 axes are +y on the -y side and -y on the +y side (the
    # model-frame axis (0, 0, -1) turned by joint 1), so a positive hip angle swings legs 1 and 3 towards -x
    # and legs 2 and 4 towards +x. "table1" has the sides the other way round, the same rule per side.
    for order, ys in (("sdf", (-1, 1, -1, 1)), ("table1", (1, -1, 1, -1))):
        m = robot.load_model(robot.RobotConfig(leg_order=order))
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        idx = robot.robot_index(m)
        feet = np.array([d.geom_xpos[m.geom(f).id].copy() for f in robot.FEET])
        np.testing.assert_allclose(feet[:, :2], [[0.055, 0.1445 * ys[0]], [0.055, 0.1445 * ys[1]],
                                                 [-0.055, 0.1445 * ys[2]], [-0.055, 0.1445 * ys[3]]], atol=1e-9)
        d.qpos[idx.hip_qpos] = 0.3
        mujoco.mj_forward(m, d)
        dx = np.array([d.geom_xpos[m.geom(f).id][0] for f in robot.FEET]) - feet[:, 0]
        # nrp: the +y side's feet forward, the -y side's backward, by 0.060 sin(0.3) m (the foot box sits
        # 0.060 m below the hip it turns about)
        np.testing.assert_allclose(dx, np.array(ys) * 0.060 * np.sin(0.3), atol=1e-9)
    with pytest.raises(ValueError, match="robot.leg_order"):
        robot.RobotConfig(leg_order="mirror")


def test_sdf_boxes_collide_where_the_nrp_collision_meshes_are():
    # With every hip at 1.2 rad the leg block's lower corner hangs 0.0566 cos + 0.037 sin = 5.5 cm below the
    # hip and the foot box only ~2.8 cm: torso centre at 0.0457 + 0.050 m, the blocks dip 5 mm into the
    # floor while the feet and the torso box stay clear. Only the sdf_boxes model touches the floor, and
    # through the four leg blocks.
    import mujoco

    for collision, want in (("feet", 0), ("sdf_boxes", 4)):
        m = robot.load_model(robot.RobotConfig(collision=collision))
        assert abs(mujoco.mj_getTotalmass(m) - 1.31) < 1e-9  # collision only: the SDF's masses stay
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        idx = robot.robot_index(m)
        d.qpos[2] = 0.0457 + 0.050
        d.qpos[idx.hip_qpos] = 1.2
        mujoco.mj_forward(m, d)
        floor = m.geom("floor").id
        touching = {int(c.geom2 if c.geom1 == floor else c.geom1) for c in d.contact[:d.ncon]}
        blocks = {g for g in touching if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
                  and np.allclose(m.geom_size[g], robot.LEG_BLOCK_HALF)}
        assert len(blocks) == want and touching == blocks, (collision, touching)


def _sdf_collision():
    return json.loads((Path(__file__).resolve().parents[1] / "docs" / "fidelity" / "sdf_collision.json").read_text())


def test_default_robot_collides_as_the_sdf_with_the_hulls_of_its_collision_meshes():
    # The facts (docs/fidelity/sdf_collision.json, scripts/measure_sdf_collision.py from the NRP model's SDF and
    # meshes): every collision element's bounds in its frame, with joint 1 at +90 deg. The default robot must
    # collide with exactly those parts (the body, 4 module bases, 4 necks, 4 leg blocks as convex hulls, and
    # the 4 one-centimetre feet) at those bounds, each on the body that moves with it; the reduced hulls keep
    # each mesh's six axis extremes, so the bounds are exact up to float32 vertex storage (1e-6 m).
    facts = _sdf_collision()
    assert robot.RobotConfig().collision == "sdf_hulls"
    m = robot.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    torso = m.body("torso").id
    rot = d.xmat[torso].reshape(3, 3)

    def torso_frame(points):
        return (points - d.xpos[torso]) @ rot

    collide = [g for g in range(m.ngeom) if (m.geom_contype[g] or m.geom_conaffinity[g]) and m.geom_bodyid[g] != 0]
    meshes = [g for g in collide if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH]
    boxes = [g for g in collide if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX]
    assert len(meshes) == 13 and sorted(m.geom(g).name for g in boxes) == sorted(robot.FEET)
    measured = []  # (low, high) in the torso frame of every mesh geom of the model
    for g in meshes:
        mid = m.geom_dataid[g]
        v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        world = d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T
        tf = torso_frame(world)
        measured.append((tf.min(0), tf.max(0), m.geom_bodyid[g]))
    expected = []  # the SDF's parts in the torso frame: each frame's origin at the keyframe + its bounds
    for name, link in facts["links"].items():
        for cname, c in link["collisions"].items():
            if not c["geometry"].startswith("mesh"):
                continue
            if link["frame"] == "torso":
                origin, body = np.zeros(3), "torso"
            else:
                sx, sy = link["quadrant"]
                anchor = np.array([0.055 * sx, 0.1445 * sy, 0.0])
                leg = next(lg for lg, mod in zip(robot.LEGS, robot.MODULES)
                           if np.allclose(np.sign(m.body(mod).pos[:2]), [sx, sy]))
                origin = anchor + (np.array([0.0, 0.0, -0.0457]) if link["frame"] == "leg" else 0.0)
                body = f"{leg}_leg" if link["frame"] == "leg" else f"{leg}_module"
            expected.append((origin + np.array(c["low_m"]), origin + np.array(c["high_m"]), m.body(body).id, cname))
    assert len(expected) == len(measured) == 13
    for low, high, body, cname in expected:
        match = [i for i, (lo, hi, b) in enumerate(measured)
                 if b == body and np.allclose(lo, low, atol=2e-5) and np.allclose(hi, high, atol=2e-5)]
        assert len(match) == 1, (cname, low, high, [(lo, hi, b) for lo, hi, b in measured if b == body])
    # The torso box and the SDF's 1 mm placeholder boxes do not collide; the feet are the SDF's 1 cm boxes.
    assert m.geom("torso").contype == 0 and m.geom("torso").conaffinity == 0
    for f in robot.FEET:
        np.testing.assert_allclose(m.geom(f).size, [0.005] * 3)
    # What the hulls change against boxes, as measured: a leg block's mesh reaches below its foot beyond
    # 15.5 deg of swing (its bounding box beyond 14.75 deg), and the meshes fill half their boxes.
    block = facts["links"]["leg1_top"]["collisions"]["leg1_top_collision"]
    assert block["below_foot_beyond_deg"] == pytest.approx(15.5) and block["hull_over_box"] < 0.6


def test_sdf_hulls_leg_block_reaches_below_the_foot_beyond_its_swing_angle():
    # With every hip at 0.2 rad (11.5 deg) each foot is the lowest point of its leg; at 0.35 rad (20 deg),
    # beyond the 15.5 deg at which the block mesh's corner reaches below the foot (sdf_collision.json), the
    # block is lower: the leg then stands on its block, as the NRP model's does.
    m = robot.load_model()
    d = mujoco.MjData(m)
    idx = robot.robot_index(m)

    def lowest(g):
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            mid = m.geom_dataid[g]
            v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
        else:
            v = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * m.geom_size[g]
        return float(np.min((d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T)[:, 2]))

    for angle, block_lower in ((0.2, False), (0.35, True)):
        mujoco.mj_resetDataKeyframe(m, d, 0)
        d.qpos[idx.hip_qpos] = angle
        mujoco.mj_kinematics(m, d)
        for leg, foot in zip(robot.LEGS, robot.FEET):
            body = m.body(f"{leg}_leg").id
            block = next(g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH)
            assert (lowest(block) < lowest(m.geom(foot).id)) == block_lower, (leg, angle)
