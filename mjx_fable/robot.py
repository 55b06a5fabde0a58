"""The Fable quadruped: MJCF loading, physics options, and batched robot variants.

Three containers, each for one kind of value (static config, batched arrays, static indices):
* `RobotConfig` (static, frozen): physics options and the model option "fixed joint angle".
* `Variant` (batchable pytree of arrays): what differs between robots of a robustness grid —
  hip damping, encoder-noise level and a piecewise-constant ground-friction schedule.
* `RobotIndex` (static numpy ints): where the hips, feet and torso live inside the model.

Batching follows mujoco_playground's domain randomisation: `batch_model` returns a batched
`mjx.Model` **and** its `in_axes` tree, where only `dof_damping` and `geom_friction` carry a batch axis.
"""


import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_fable import physics
from mjx_fable import actuator as actuator_lib

MODEL_PATH = Path(__file__).parent / "models" / "fable_quadruped.xml"
LEGS = ("lf", "rf", "lh", "rh")  # Table 1 order: legs 1..4
N_LEGS = len(LEGS)  # hips, CPG oscillators, cerebellar modules: one per leg
HIP_JOINTS = tuple(f"{leg}_hip" for leg in LEGS)
FEET = tuple(f"{leg}_foot" for leg in LEGS)
MODULES = tuple(f"{leg}_module" for leg in LEGS)
LEG_LENGTH = 0.0457 + 0.060  # joint 1 -> foot centre, m
FOOT_HALF = 0.005  # half side of the 1 cm foot box, m
MOTOR_LIMIT = 1.56  # N m, effort limit of a Fable module
MIN_FRICTION = 1e-4  # floor on the friction written into MJX (0 itself gives NaN there)

HIP_CONVENTIONS = ("nrp", "uniform")
FEET_SHAPES = ("box", "sphere")
COLLISIONS = ("sdf_hulls", "sdf_boxes", "feet")
HULLS_PATH = Path(__file__).parent / "models" / "sdf_hulls.json"
LEG_ORDERS = ("table1", "sdf")
# The NRP model's collision meshes as boxes (stolu/DTU_Neurorobotics fable_model/4_legs_model.sdf and its
# meshes' bounding boxes, measured from the .dae vertices): each leg link's top.dae spans 7.4 x 7.4 cm
# across the leg and from 1.2 cm above the hip to 5.66 cm below it (the 1 cm foot box, 6 cm below,
# protrudes 0.9 cm beyond it); each module's base.dae, lumped into the body, spans 8.6 x 10.6 x 8.6 cm
# outward from the body's side at x = +-0.055.
LEG_BLOCK_POS = (0.0, 0.0, -0.0223)  # m, in the leg body's frame (hip at the origin, foot at -0.06 z)
LEG_BLOCK_HALF = (0.037, 0.037, 0.0343)
BASE_BLOCK_POS = (0.055, 0.103, 0.0)  # m, in the torso's frame, mirrored to every corner
BASE_BLOCK_HALF = (0.043, 0.053, 0.043)
LEG_INERTIALS = ("offset", "sdf")
LEG_MASS = 0.1  # kg, the top (leg) link of a Fable module (SDF)
# The SDF's leg link: centre of mass on the hip axis, inertia 2.45e-4 kg m^2 about that axis (its izz; the
# SDF link frame has z along joint 2). In MuJoCo's leg body frame the hip axis is y, and with the centre of
# mass at the joint (the body origin) no parallel-axis term is added, so 2.45e-4 goes in the y slot of the
# CoM-frame diagonal. The SDF gives no other component: a large inertia about y means mass spread in
# the x-z plane, for which I_x + I_z >= I_y (MuJoCo rejects less); each is set to 0.525 I_y, i.e. a thin
# plate with a little thickness. They enter only the torso's roll and yaw (joint 1 is fixed).
OFFSET_LEG_POS = (0.0, 0.0, -0.03)  # m, the "offset" leg CoM below the hip
OFFSET_LEG_INERTIA = (4.7e-5, 4.7e-5, 3.4e-5)  # kg m^2, about that CoM
SDF_LEG_IYY = 2.45e-4
SDF_LEG_INERTIA = (0.525 * SDF_LEG_IYY, SDF_LEG_IYY, 0.525 * SDF_LEG_IYY)  # kg m^2, diagonal, CoM frame

_SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
_CONES = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}


def _check(cond: bool, key: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"robot.{key}: {msg}")


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Physics and model options. Defaults are the measured choice of docs/physics.md.

    timestep: physics step, s. control_period: controller period, s (an integer multiple of timestep).
    iterations / ls_iterations: constraint-solver and line-search iterations. fixed_joint_deg: the
    baked angle of joint 1 (90 = legs down). armature: reflected rotor inertia of a hip, kg m^2 (not
    needed for stability, docs/physics.md; kept because the paper's evolved gaits walk forward only with
    it, docs/decisions.md "SDF dynamics").
    hip_frictionloss: Coulomb friction of a hip, N m (the SDF's 1.0 stalls the PID-only gaits; 0.1 is
    kept, docs/decisions.md "SDF dynamics"). leg_inertial: the leg link's mass distribution — "sdf" (the
    NRP model's: centre of mass on the hip axis, 2.45e-4 kg m^2 about it) or "offset" (centre of mass
    3 cm below the hip, 1.37e-4 kg m^2 about it); see `_set_leg_inertial`. hip_convention: what a positive hip angle means —
    "nrp" (the NRP model the paper used: left feet swing forward, right feet backward) or "uniform"
    (every foot forward); see `hip_axis`. foot: the contact shape of a foot — "box" (the SDF's 1 cm cube;
    MJX makes up to 4 contacts per foot) or "sphere" (radius FOOT_HALF at the same centre, so the
    standing height is the same; one contact per foot, the point foot of docs/physics.md's GPU table).
    backend: who steps the physics (mjx_fable.physics) — "mjx" (MJX, on the JAX device: a GPU pays at
    large batches), "native" (C MuJoCo on the host's cores through one callback per control step) or
    "auto" (`physics.choose`: native on a CPU, MJX on an accelerator). It changes nothing in the model.
    collision: what touches the floor: "sdf_hulls" (the default: the NRP model's collision geometry — the
    body, the four module bases, each neck and each leg block as the convex hulls of their meshes, and
    the 1 cm feet; `sdf_hulls`, docs/physics.md "Contact"), "sdf_boxes" (the torso box, the feet, and the
    bounding boxes of the leg blocks and module bases, which over-reach the meshes; LEG_BLOCK_*,
    BASE_BLOCK_*) or "feet" (the torso box and the 1 cm foot boxes only, mjx_fable before issue 25).
    leg_order: where the genome's legs 1-4 stand: "table1" (Table 1's names: 1 left front, 2 right
    front, 3 left hind, 4 right hind, with +x forward) or "sdf" (where the NRP model's leg1..leg4 are:
    1 and 3 on the -y side, 2 and 4 on the +y side, i.e. left and right swapped), the hip axes following
    each leg's side (`hip_axis`).
    actuator: what reaches a hip from the command (mjx_fable.actuator): "direct" (held over the
    control period) or "gazebo_effort" (Gazebo's apply_joint_effort jobs of `effort_duration` s each,
    one per control period, summed, each truncated to the motor limit). effort_duration: s.
    torso_contact: whether the torso box collides with the floor (off, a flipped robot sinks through
    it; the fall is still detected from the torso's orientation). Hip damping and ground friction are per-robot quantities:
    they live in `Variant` (the MJCF's 0.15 N m s/rad and friction 1 are the nominal robot).
    """

    timestep: float = 0.002
    control_period: float = 0.02
    solver: str = "newton"
    cone: str = "elliptic"
    iterations: int = 8
    ls_iterations: int = 8
    fixed_joint_deg: float = 90.0
    armature: float = 0.001
    hip_frictionloss: float = 0.1
    leg_inertial: str = "sdf"
    hip_convention: str = "nrp"
    foot: str = "box"
    torso_contact: bool = True
    backend: str = "auto"
    actuator: str = "gazebo_effort"
    effort_duration: float = 0.08
    collision: str = "sdf_hulls"
    leg_order: str = "sdf"

    def __post_init__(self):
        _check(0.0 < self.timestep <= 0.01, "timestep", f"must lie in (0, 0.01] s, got {self.timestep}")
        ratio = self.control_period / self.timestep
        _check(
            self.timestep <= self.control_period <= 1.0 and abs(ratio - round(ratio)) < 1e-6,
            "control_period",
            f"must be a positive integer multiple of timestep={self.timestep}, at most 1 s, got {self.control_period}",
        )
        _check(self.solver in _SOLVERS, "solver", f"must be one of {sorted(_SOLVERS)}, got {self.solver!r}")
        _check(self.cone in _CONES, "cone", f"must be one of {sorted(_CONES)}, got {self.cone!r}")
        _check(1 <= self.iterations <= 100, "iterations", f"must lie in [1, 100], got {self.iterations}")
        _check(1 <= self.ls_iterations <= 100, "ls_iterations", f"must lie in [1, 100], got {self.ls_iterations}")
        _check(0.0 < self.fixed_joint_deg <= 90.0, "fixed_joint_deg", f"must lie in (0, 90], got {self.fixed_joint_deg}")
        _check(self.armature >= 0.0, "armature", f"must be >= 0, got {self.armature}")
        _check(self.hip_frictionloss >= 0.0, "hip_frictionloss", f"must be >= 0, got {self.hip_frictionloss}")
        _check(
            self.leg_inertial in LEG_INERTIALS,
            "leg_inertial",
            f"must be one of {list(LEG_INERTIALS)}, got {self.leg_inertial!r}",
        )
        _check(
            self.hip_convention in HIP_CONVENTIONS,
            "hip_convention",
            f"must be one of {list(HIP_CONVENTIONS)}, got {self.hip_convention!r}",
        )
        _check(self.backend in physics.BACKENDS, "backend",
               f"must be one of {list(physics.BACKENDS)}, got {self.backend!r}")
        _check(self.foot in FEET_SHAPES, "foot", f"must be one of {list(FEET_SHAPES)}, got {self.foot!r}")
        _check(self.leg_order in LEG_ORDERS, "leg_order", f"must be one of {list(LEG_ORDERS)}, got {self.leg_order!r}")
        _check(self.collision in COLLISIONS, "collision", f"must be one of {list(COLLISIONS)}, got {self.collision!r}")
        _check(self.actuator in actuator_lib.ACTUATORS, "actuator",
               f"must be one of {list(actuator_lib.ACTUATORS)}, got {self.actuator!r}")
        _check(self.timestep - 1e-9 <= self.effort_duration <= 10.0, "effort_duration",
               f"must lie in [timestep={self.timestep}, 10] s, got {self.effort_duration}")

    @property
    def actuator_weights(self) -> np.ndarray:
        """The actuator's (substeps, J) weights over the last J commands (mjx_fable.actuator)."""
        return actuator_lib.weights(self.actuator, self.effort_duration, self.control_period, self.timestep)

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return int(round(self.control_period / self.timestep))

    def steps(self, seconds: float) -> int:
        """Control steps in `seconds` (rounded to the nearest whole step): the one conversion of a time
        into control steps, for every duration, window and horizon."""
        return int(round(seconds / self.control_period))


def _module_quat(leg: str, fixed_joint_deg: float) -> np.ndarray:
    """Orientation of a module's joint-1 frame for a fixed joint-1 angle.

    The MJCF is written for 90 deg (legs down, identity). For angle a the frame turns about the body's
    long axis (x) by (90 - a) deg, outward: +x rotation on the left (y > 0), -x on the right, so a = 0
    points the legs straight out sideways.
    """
    sign = 1.0 if leg[0] == "l" else -1.0
    half = math.radians(sign * (90.0 - fixed_joint_deg)) / 2.0
    return np.array([math.cos(half), math.sin(half), 0.0, 0.0])


def hip_axis(leg: str, convention: str) -> np.ndarray:
    """Joint-2 axis of a leg in its module frame: the one place the hip sign convention lives.

    With joint 1 at +90 deg the NRP model's (`4_legs_model.sdf`) joint-2 axes end up mirrored between the
    sides: a positive angle swings a left foot forward (+x) and a right foot backward, and the CPG's angle
    went to the joint as it was (docs/decisions.md, "Hip sign"). Axis (0, -1, 0) swings a foot forward for a
    positive angle; "nrp" gives the right legs (0, +1, 0), "uniform" gives every leg (0, -1, 0). Because
    the sign is in the model, q, the reference, its clipping, the PID, the torque, the RMSE and the traces
    are all in the paper's joint coordinates.
    """
    forward = np.array([0.0, -1.0, 0.0])
    if convention == "nrp" and leg[0] == "r":
        return -forward
    return forward


def _set_leg_inertial(body, kind: str) -> None:
    """Write a leg body's inertial (MjSpec body) for `RobotConfig.leg_inertial`; both kinds are written, so
    the MJCF's own values (the "sdf" ones) do not matter.

    "sdf" puts the CoM on the hip (the body origin is the joint) with SDF_LEG_INERTIA. "offset" is the
    earlier mjx_fable guess: 0.1 kg 3 cm below the hip, 4.7e-5 kg m^2 about the CoM (1.37e-4 about the hip).
    """
    body.mass = LEG_MASS
    body.iquat = [1.0, 0.0, 0.0, 0.0]
    body.explicitinertial = True
    if kind == "sdf":
        body.ipos = [0.0, 0.0, 0.0]
        body.inertia = list(SDF_LEG_INERTIA)
    else:
        body.ipos = list(OFFSET_LEG_POS)
        body.inertia = list(OFFSET_LEG_INERTIA)


def _collide_geom(body, pos=(0.0, 0.0, 0.0), size=None, mesh: str | None = None, name: str = ""):
    """A collision-only geom on `body`: a box of half sizes `size` at `pos`, or the convex mesh `mesh` (its
    vertices in the body frame). It collides with the floor only (the MJCF's "collide" class) and has no
    mass: the SDF's masses and inertias stay where the MJCF puts them."""
    g = body.add_geom()
    if name:
        g.name = name
    if mesh is None:
        g.type, g.pos, g.size = mujoco.mjtGeom.mjGEOM_BOX, list(pos), list(size)
    else:
        g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, mesh
    g.contype, g.conaffinity, g.condim = 1, 2, 3
    g.density = 0.0
    g.rgba = [0.2, 0.2, 0.2, 0.35]
    return g


@functools.cache
def sdf_hulls() -> tuple[dict, ...]:
    """The NRP model's collision meshes as reduced convex hulls (mjx_fable/models/sdf_hulls.json, written by
    scripts/measure_sdf_collision.py): each part's frame ("torso", "module", "leg"), its quadrant (sign of x,
    sign of y of the leg or base it belongs to; None for the body) and its vertices in that frame, m."""
    try:
        doc = json.loads(HULLS_PATH.read_text())
        parts = tuple(doc["parts"])
    except (OSError, ValueError, KeyError) as e:
        raise FileNotFoundError(f"robot.collision=sdf_hulls: cannot read {HULLS_PATH}: {e}") from None
    return parts


def _add_sdf_hulls(spec: mujoco.MjSpec) -> None:
    """`robot.collision=sdf_hulls`: the SDF's collision meshes as convex hulls, each on the body it moves
    with — the body's own shape on the torso (replacing the torso box's contact), the four module bases on
    the torso, each neck on its module, each leg block on its leg — matched to our legs by where they
    stand (quadrant), so that `leg_order` moves the SDF's parts with the legs that own them."""
    spec.geom("torso").contype = 0
    spec.geom("torso").conaffinity = 0
    where = {}
    for leg, module in zip(LEGS, MODULES):
        x, y, _ = spec.body(module).pos
        where[(int(np.sign(x)), int(np.sign(y)))] = leg
    for i, part in enumerate(sdf_hulls()):
        mesh = spec.add_mesh()
        mesh.name = f"sdf_hull_{i}"
        mesh.uservert = np.asarray(part["vertices_m"], np.float64).reshape(-1).tolist()
        if part["frame"] == "torso":
            body = spec.body("torso")
        else:
            leg = where[tuple(part["quadrant"])]
            body = spec.body(f"{leg}_module" if part["frame"] == "module" else f"{leg}_leg")
        name = "torso_hull" if part["frame"] == "torso" and part["quadrant"] is None else ""
        _collide_geom(body, mesh=mesh.name, name=name)


def load_model(cfg: RobotConfig = RobotConfig(), path: str | Path = MODEL_PATH) -> mujoco.MjModel:
    """Compile the Fable MJCF with the physics options of `cfg` (native MuJoCo, float64)."""
    return load_spec(cfg, path).compile()


def load_spec(cfg: RobotConfig = RobotConfig(), path: str | Path = MODEL_PATH) -> mujoco.MjSpec:
    """The Fable MJCF as an MjSpec with the physics options of `cfg`, not yet compiled (load_model
    compiles it; mjx_fable.render adds a floor texture first, which changes nothing else)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"robot model not found: {path}")
    spec = mujoco.MjSpec.from_file(str(path))
    spec.option.timestep = cfg.timestep
    spec.option.iterations = cfg.iterations
    spec.option.ls_iterations = cfg.ls_iterations
    spec.option.solver = _SOLVERS[cfg.solver]
    spec.option.cone = _CONES[cfg.cone]
    if cfg.leg_order == "sdf":  # legs 1-4 where the SDF's leg1..leg4 stand: the sides swapped
        for module in MODULES:
            pos = list(spec.body(module).pos)
            spec.body(module).pos = [pos[0], -pos[1], pos[2]]
    side = {leg: ("l" if spec.body(module).pos[1] > 0 else "r") for leg, module in zip(LEGS, MODULES)}
    for leg, module in zip(LEGS, MODULES):
        spec.body(module).quat = _module_quat(side[leg], cfg.fixed_joint_deg)
    for leg, name in zip(LEGS, HIP_JOINTS):
        _set_leg_inertial(spec.body(f"{leg}_leg"), cfg.leg_inertial)
        joint = spec.joint(name)
        joint.axis = hip_axis(side[leg], cfg.hip_convention)
        joint.armature = cfg.armature
        joint.frictionloss = cfg.hip_frictionloss
    for name in FEET:
        if cfg.foot == "sphere":
            geom = spec.geom(name)
            geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
            geom.size = [FOOT_HALF, 0.0, 0.0]
    if cfg.collision == "sdf_boxes":
        for leg in LEGS:
            _collide_geom(spec.body(f"{leg}_leg"), pos=LEG_BLOCK_POS, size=LEG_BLOCK_HALF)
        for sx in (1.0, -1.0):
            for sy in (1.0, -1.0):
                x, y, z = BASE_BLOCK_POS
                _collide_geom(spec.body("torso"), pos=(sx * x, sy * y, z), size=BASE_BLOCK_HALF)
    elif cfg.collision == "sdf_hulls":
        _add_sdf_hulls(spec)
    # Overlapping effort jobs sum past one command's limit; MuJoCo's ctrlrange must let them through.
    reach = actuator_lib.peak_gain(cfg.actuator_weights) * MOTOR_LIMIT
    for name in HIP_JOINTS:
        spec.actuator(name).ctrlrange = [-reach, reach]
    if not cfg.torso_contact:
        for name in ("torso", "torso_hull"):
            geom = spec.geom(name)
            if geom is not None:
                geom.contype = 0
                geom.conaffinity = 0
    # Standing height: the feet just touch the floor for the chosen joint-1 angle.
    height = LEG_LENGTH * math.sin(math.radians(cfg.fixed_joint_deg)) + FOOT_HALF
    key = spec.keys[0]
    qpos = np.array(key.qpos)
    qpos[2] = height
    key.qpos = qpos
    spec.body("torso").pos = [0.0, 0.0, height]
    return spec


class RobotIndex(NamedTuple):
    """Static indices into the model (numpy ints; closed over, never traced)."""

    hip_qpos: np.ndarray  # shape=(4,), qpos addresses of the hips
    hip_dof: np.ndarray  # shape=(4,), dof addresses of the hips
    friction_geoms: np.ndarray  # floor + every colliding robot geom
    torso_body: int
    key_qpos: np.ndarray  # standing keyframe, shape=(nq,)
    joint_low: np.ndarray  # shape=(4,), rad
    joint_high: np.ndarray  # shape=(4,), rad


def robot_index(m: mujoco.MjModel) -> RobotIndex:
    jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in HIP_JOINTS]
    collide = np.nonzero((m.geom_contype != 0) | (m.geom_conaffinity != 0))[0]
    return RobotIndex(
        hip_qpos=np.asarray(m.jnt_qposadr[jid]),
        hip_dof=np.asarray(m.jnt_dofadr[jid]),
        friction_geoms=collide,
        torso_body=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso"),
        key_qpos=np.array(m.key_qpos[0]),
        joint_low=np.array(m.jnt_range[jid, 0]),
        joint_high=np.array(m.jnt_range[jid, 1]),
    )


NOMINAL_DAMPING = 0.15  # N m s/rad, the SDF's hip damping (the nominal robot)
# The paper's perturbed robots (the robustness grid, robust evolution): hip damping ~ U(PERTURBED_DAMPING)
# N m s/rad and encoder noise ~ U(PERTURBED_NOISE) (a fraction of the signal).
PERTURBED_DAMPING = (0.08, 0.25)
PERTURBED_NOISE = (0.0, 0.10)
MAX_DAMPING = 10.0  # N m s/rad, the largest hip damping any command accepts (66 x the nominal robot's)


class Variant(NamedTuple):
    """One robot-in-an-environment, batchable (stack along axis 0 for a batch).

    hip_damping: (), N m s/rad, all four hips. noise_level: (), encoder noise as a fraction of the
    signal (0.1 = 10 %). friction_times: (S,), s, the start time of each friction segment
    (friction_times[0] = 0). friction_values: (S,), the ground friction coefficient in each segment.
    """

    hip_damping: jax.Array
    noise_level: jax.Array
    friction_times: jax.Array
    friction_values: jax.Array

    @property
    def n_segments(self) -> int:
        return self.friction_values.shape[-1]


def _real():
    """The default real dtype: float32, or float64 under x64 (so a float64 evaluation gets the variant's
    exact values, not their float32 roundings)."""
    return jnp.result_type(float)


def make_variant(
    hip_damping: float = NOMINAL_DAMPING,
    noise_level: float = 0.0,
    friction: float | tuple[tuple[float, float], ...] = 1.0,
) -> Variant:
    """A single variant. `friction` is a coefficient or a schedule ((t0=0, mu0), (t1, mu1), ...)."""
    if isinstance(friction, (int, float)):
        schedule = ((0.0, float(friction)),)
    else:
        schedule = tuple((float(t), float(mu)) for t, mu in friction)
    times = np.array([t for t, _ in schedule])
    values = np.array([mu for _, mu in schedule])
    if times.size == 0 or times[0] != 0.0 or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise ValueError(f"friction schedule: times must start at 0 and increase strictly, got {times.tolist()}")
    if not np.all((values >= 0) & (values <= 5)):  # (NaN fails too)
        raise ValueError(f"friction schedule: coefficients must lie in [0, 5], got {values.tolist()}")
    if not 0.0 <= noise_level <= 1.0:
        raise ValueError(f"noise_level must lie in [0, 1] (fraction of the signal), got {noise_level}")
    if not 0.0 <= hip_damping <= MAX_DAMPING:  # (NaN fails too)
        raise ValueError(f"hip_damping must lie in [0, {MAX_DAMPING:g}] N m s/rad, got {hip_damping}")
    return Variant(
        hip_damping=jnp.asarray(hip_damping, _real()),
        noise_level=jnp.asarray(noise_level, _real()),
        friction_times=jnp.asarray(times, _real()),
        friction_values=jnp.asarray(values, _real()),
    )


def stack_variants(variants: list[Variant]) -> Variant:
    """Stack single variants into a batch (all must have the same number of friction segments)."""
    if not variants:
        raise ValueError("stack_variants: need at least one variant")
    segments = {v.n_segments for v in variants}
    if len(segments) != 1:
        raise ValueError(f"stack_variants: all variants need the same number of friction segments, got {segments}")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *variants)


def random_robots(
    key: jax.Array,
    n: int,
    damping_range: tuple[float, float] = PERTURBED_DAMPING,
    noise_range: tuple[float, float] = PERTURBED_NOISE,
) -> tuple[jax.Array, jax.Array]:
    """The paper's perturbed robot population: (hip_damping (n,), noise_level (n,))."""
    k_damp, k_noise = jax.random.split(key)
    damping = jax.random.uniform(k_damp, (n,), minval=damping_range[0], maxval=damping_range[1])  # U(damping_range)
    noise = jax.random.uniform(k_noise, (n,), minval=noise_range[0], maxval=noise_range[1])  # U(noise_range)
    return damping, noise


def grid(hip_damping, noise_level, frictions) -> Variant:
    """Cartesian product robots x frictions, robot-major: index = robot * n_frictions + friction."""
    damping = np.asarray(hip_damping, np.float64).reshape(-1)
    noise = np.asarray(noise_level, np.float64).reshape(-1)
    mu = np.asarray(frictions, np.float64).reshape(-1)
    if damping.shape != noise.shape:
        raise ValueError(f"grid: hip_damping {damping.shape} and noise_level {noise.shape} differ in shape")
    n_r, n_f = damping.size, mu.size
    return Variant(
        hip_damping=jnp.asarray(np.repeat(damping, n_f), _real()),
        noise_level=jnp.asarray(np.repeat(noise, n_f), _real()),
        friction_times=jnp.zeros((n_r * n_f, 1), _real()),
        friction_values=jnp.asarray(np.tile(mu, n_r)[:, None], _real()),
    )


def apply_variant(mx: mjx.Model, index: RobotIndex, variant: Variant, friction: jax.Array | None = None) -> mjx.Model:
    """Write one variant's hip damping and (current) ground friction into a model (pure)."""
    mu = floor_friction(variant.friction_values[0] if friction is None else friction)
    damping = mx.dof_damping.at[index.hip_dof].set(variant.hip_damping)
    return set_friction(mx, index, mu).tree_replace({"dof_damping": damping})


def floor_friction(mu: jax.Array) -> jax.Array:
    """MJX divides by the friction coefficient (exactly 0 gives NaN); MIN_FRICTION = 1e-4 behaves like
    frictionless ice and matches native MuJoCo at 0 (docs/physics.md)."""
    return jnp.maximum(mu, MIN_FRICTION)


def set_friction(mx: mjx.Model, index: RobotIndex, mu: jax.Array) -> mjx.Model:
    """Write a ground friction coefficient into the floor and every colliding robot geom (pure)."""
    return mx.tree_replace({"geom_friction": mx.geom_friction.at[index.friction_geoms, 0].set(mu)})


def batch_model(mx: mjx.Model, index: RobotIndex, variants: Variant) -> tuple[mjx.Model, mjx.Model]:
    """A model batched over the leading axis of `variants`, and its in_axes tree.

    Only `dof_damping` (V, nv) and `geom_friction` (V, ngeom, 3) carry a batch axis; the friction
    written is each variant's first segment (the rollout updates it when the schedule moves on).
    """
    per = jax.vmap(lambda v: apply_variant(mx, index, v))(variants)
    batched = mx.tree_replace({"dof_damping": per.dof_damping, "geom_friction": per.geom_friction})
    in_axes = jax.tree.map(lambda _: None, mx)
    in_axes = in_axes.tree_replace({"dof_damping": 0, "geom_friction": 0})
    return batched, in_axes


def friction_at(variant: Variant, t: jax.Array) -> jax.Array:
    """Piecewise-constant ground friction of a schedule at time t (s)."""
    seg = jnp.sum(t >= variant.friction_times) - 1
    return variant.friction_values[jnp.clip(seg, 0, variant.n_segments - 1)]


# docs/physics.md: with the pyramidal cone the robot bounces and blows up at mu <= 0.05, natively too.
PYRAMIDAL_MIN_FRICTION = 0.05


def check_cone_friction(cone: str, frictions, key: str) -> None:
    """Reject ground frictions the chosen friction cone cannot simulate (ValueError naming `key`).

    Args:
      cone: RobotConfig.cone. frictions: every coefficient a run will meet (schedule values included).
      key: the config key or option the frictions came from, for the message.
    """
    low = [float(mu) for mu in np.ravel(np.asarray(frictions, np.float64)) if mu <= PYRAMIDAL_MIN_FRICTION]
    if cone == "pyramidal" and low:
        raise ValueError(
            f"{key}: friction {low[0]} <= {PYRAMIDAL_MIN_FRICTION} with robot.cone=pyramidal, which blows up "
            "there (docs/physics.md); use robot.cone=elliptic for low-friction grounds"
        )

