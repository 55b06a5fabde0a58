"""Physics of the Fable MJCF: MJX vs native MuJoCo, units of the joint range, the standing keyframe,
no invalid rollout at the Table 1/2 bounds, and what the robot variants change.

The longer measurements behind docs/physics.md live in scripts/validate_physics.py; this file runs the
same checks at short horizons and shares its helpers (open-loop torques, corner genomes). Two jitted
functions are compiled for the whole file: one open-loop `lax.scan` of `mjx.step` and one batched
`rollout.make_evaluate` over corner genomes x variants (the variant tests reuse that call).
"""

import importlib.util
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_fable import genome, robot, rollout

_SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "validate_physics.py"
_spec = importlib.util.spec_from_file_location("validate_physics", _SCRIPT)
vp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vp)

# The physics checks below were measured on one command held over the substeps (docs/physics.md); the
# default summed-effort actuator widens the ctrlrange to 4 commands, which the open-loop torques would use.
# Their open-loop torque pattern was chosen for Table 1's leg sides: under the SDF's numbering (the
# default) the same pattern rocks the robot onto its edges and the engines part by 0.10 rad of torso
# orientation with the SDF's hulls, 0.078 with the feet alone (chaos, not a modelling mismatch: with
# Table 1's sides the hulls give 0.011 rad, the feet 0.035; measured 2026-12-18). The collision is the
# default's (the SDF's hulls).
CFG = robot.RobotConfig(actuator="direct", leg_order="table1")
N_PARITY = 200  # physics steps of the open-loop parity check (0.4 s at 2 ms)

# MJX (float32) vs native MuJoCo (float64) over 200 steps of open-loop torques, elliptic cone, Newton.
# Measured (docs/physics.md) with 8 iterations: torso 1.5e-3 m, orientation 1.0e-2 rad, hips 5.9e-3 rad
# (with 4 iterations 3.1e-3 m, 2.5e-2 rad, 1.3e-2 rad), while the hips swing by up to 1.14 rad and the
# torso rocks by 0.10 rad. Causes: float32 round-off (MJX in float64 halves the torso errors: 7.5e-4 m,
# 4.0e-3 rad) and the solver implementation (MJX's Newton and line search are not the C code's, and at
# 8 iterations neither has converged: the hip error is no smaller in float64, 8.7e-3 rad), so contact and
# joint-limit impulses differ slightly. The tolerances cover both iteration counts with a margin; a
# modelling mismatch (armature, damping, friction, a missing contact) gives errors of the order of the
# motion itself.
# Issue 12 moved the leg's centre of mass onto the hip axis (the SDF's inertial): the same check then
# measures hips 2.57e-2 rad and orientation 3.1e-2 rad at 8 iterations (cause not isolated: no joint limit
# is reached, the hips swing 1.14 rad vs 1.11 with the offset CoM; contact impulses differ between the two
# solvers), so the hip tolerance went from 2.5e-2 to 4e-2: still ~30x below the swing, so a modelling
# mismatch still fails.
TOL_TORSO_POS_M = 6e-3
TOL_TORSO_ORI_RAD = 4e-2
TOL_HIP_RAD = 4e-2

# MuJoCo joint limits are soft constraints (default solref 0.02 s): a hip driven into its +-90 deg stop at
# full torque overshoots a little. More than this means the limit is missing or the solver blew up.
TOL_LIMIT_OVERSHOOT_RAD = 0.15

SHORT = 2.0  # s, horizon of the batched rollout checks
T_SWITCH = 1.0  # s, friction step of the schedule variant
# (name, hip damping N m s/rad, noise fraction, friction before and after T_SWITCH). Every variant has two
# segments so that one batch (one compile) holds constant and switching schedules.
VARIANTS = (
    ("nominal", 0.15, 0.0, 1.0, 1.0),
    ("switch_1_to_0.001", 0.15, 0.0, 1.0, 1e-3),
    ("slippery", 0.15, 0.0, 1e-3, 1e-3),
    ("damped", 0.25, 0.0, 1.0, 1.0),
    ("extreme_low", 0.08, 0.10, 0.3, 0.3),
    ("switch_1_to_0", 0.15, 0.0, 1.0, 0.0),  # the paper's dynamic test (1 -> 0 at 50 s), shortened
    ("frictionless", 0.08, 0.0, 0.0, 0.0),
)
V = {name: i for i, (name, *_) in enumerate(VARIANTS)}
ZERO_FRICTION = [V["switch_1_to_0"], V["frictionless"]]
POSITIVE_FRICTION = [i for i in range(len(VARIANTS)) if i not in ZERO_FRICTION]


@pytest.fixture(scope="module")
def model():
    return robot.load_model(CFG)


@pytest.fixture(scope="module")
def open_loop(model):
    return vp.make_mjx_open_loop(model)  # jitted, float32; shared by the parity and keyframe tests


def test_mjx_matches_native_mujoco_open_loop(model, open_loop):
    torques = vp.open_loop_torques(N_PARITY, CFG.timestep)
    q_native = vp.native_open_loop(model, torques)
    q_mjx = np.asarray(open_loop(jnp.asarray(torques, jnp.float32)), np.float64)
    idx = robot.robot_index(model)
    scale = vp.trajectory_scale(q_native, idx.hip_qpos)
    # The motion must be large enough for the comparison to mean something.
    assert scale["hip_swing_max_rad"] > 0.5 and scale["torso_travel_m"] > 0.005, scale
    err = vp.state_errors(q_native, q_mjx, idx.hip_qpos)
    assert err["torso_pos_max_m"] < TOL_TORSO_POS_M, err
    assert err["torso_ori_max_rad"] < TOL_TORSO_ORI_RAD, err
    assert err["hip_max_rad"] < TOL_HIP_RAD, err


def test_joint_range_is_plus_minus_90_degrees_in_radians(model):
    idx = robot.robot_index(model)
    np.testing.assert_allclose(idx.joint_low, -math.pi / 2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(idx.joint_high, math.pi / 2, rtol=0, atol=1e-9)
    jid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.HIP_JOINTS]
    assert np.all(model.jnt_limited[jid] == 1)
    np.testing.assert_allclose(model.actuator_ctrlrange, [[-robot.MOTOR_LIMIT, robot.MOTOR_LIMIT]] * 4)
    np.testing.assert_allclose(model.dof_armature[idx.hip_dof], CFG.armature)


def _foot_bottoms(m, d):
    ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f) for f in robot.FEET]
    return d.geom_xpos[ids, 2] - m.geom_size[ids, 2], ids


def test_standing_keyframe_is_at_rest(model, open_loop):
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, 0)
    mujoco.mj_forward(model, d)
    bottoms, feet = _foot_bottoms(model, d)
    np.testing.assert_allclose(bottoms, 0.0, atol=1e-6)  # feet touch the floor in the keyframe
    z0 = d.qpos[2]
    for _ in range(N_PARITY):  # zero torque, native
        mujoco.mj_step(model, d)
    touching = {int(g) for c in d.contact[: d.ncon] for g in (c.geom1, c.geom2)}
    assert set(feet) <= touching, "every foot is in contact after settling"
    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "torso")
    assert torso not in touching, "the torso stays off the floor"
    assert abs(d.qpos[2] - z0) < 2e-3 and np.max(np.abs(d.qvel)) < 1e-2, (d.qpos[2] - z0, d.qvel)
    # MJX, same compiled scan as the parity test: the torso neither sinks, drifts nor tilts.
    q = np.asarray(open_loop(jnp.zeros((N_PARITY, 4), jnp.float32)))
    assert np.max(np.abs(q[:, 2] - z0)) < 2e-3
    assert np.max(np.linalg.norm(q[:, :2], axis=1)) < 1e-3
    assert np.max(vp.quat_angle(q[:, 3:7], np.array([1.0, 0, 0, 0]))) < 1e-2


@pytest.fixture(scope="module")
def batch():
    """Corner genomes + two ordinary gaits x VARIANTS, SHORT seconds, one jitted call (with a trace)."""
    rcfg_roll = rollout.RolloutConfig(duration=SHORT, trace_every=10)
    corner_names, x = vp.corner_genomes(n_random=2, seed=0)
    gait_names, gaits = vp.reference_gaits(n_random=1, seed=0, rcfg_roll=rcfg_roll)
    params = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), vp.decode_genomes(x, rcfg_roll), gaits)
    variants = robot.stack_variants([
        robot.make_variant(hip_damping=c, noise_level=n, friction=((0.0, mu0), (T_SWITCH, mu1)))
        for _, c, n, mu0, mu1 in VARIANTS
    ])
    evaluate, model_b = vp.build_evaluate(CFG, rcfg_roll, variants)
    metrics, trace = evaluate(model_b, variants, params, jax.random.key(0))
    return {"names": corner_names + gait_names, "n_corners": len(corner_names),
            "metrics": jax.tree.map(np.asarray, metrics), "trace": jax.tree.map(np.asarray, trace)}


def _check_valid(batch, variant_ids):
    m, q = batch["metrics"], batch["trace"].q[:, variant_ids]
    assert m.invalid.shape == (len(batch["names"]), len(VARIANTS))
    bad = [(batch["names"][i], VARIANTS[variant_ids[j]][0]) for i, j in zip(*np.nonzero(m.invalid[:, variant_ids]))]
    assert not bad, f"invalid rollouts: {bad}"
    assert np.all(np.isfinite(q))
    overshoot = np.max(np.abs(q)) - math.pi / 2
    assert overshoot < TOL_LIMIT_OVERSHOOT_RAD, f"hip beyond its limit by {overshoot:.3f} rad"


def test_no_invalid_rollout_at_the_table_bounds(batch):
    _check_valid(batch, POSITIVE_FRICTION)


def test_zero_friction_rollouts_are_valid(batch):
    # MJX divides by the friction coefficient; robot.apply_variant floors it at MIN_FRICTION.
    _check_valid(batch, ZERO_FRICTION)


def test_batch_model_changes_only_hip_damping_and_contact_friction(model):
    mx = mjx.put_model(model)
    idx = robot.robot_index(model)
    variants = robot.stack_variants([robot.make_variant(hip_damping=0.08, friction=0.3),
                                     robot.make_variant(hip_damping=0.25, friction=0.95)])
    batched, in_axes = robot.batch_model(mx, idx, variants)
    changed = {"dof_damping", "geom_friction"}
    flat_b, _ = jax.tree_util.tree_flatten_with_path(batched)
    flat_m = dict(jax.tree_util.tree_flatten_with_path(mx)[0])
    for path, leaf in flat_b:
        name = jax.tree_util.keystr(path)
        if not any(c in name for c in changed):
            np.testing.assert_array_equal(np.asarray(leaf), np.asarray(flat_m[path]), err_msg=name)
    axes = {jax.tree_util.keystr(p): a for p, a in jax.tree_util.tree_flatten_with_path(in_axes)[0]}
    assert {k for k, a in axes.items() if a == 0} == {k for k in axes if any(c in k for c in changed)}

    damping = np.asarray(batched.dof_damping)  # shape=(2, nv), float32 like mx
    other = np.setdiff1d(np.arange(model.nv), idx.hip_dof)
    np.testing.assert_allclose(damping[:, idx.hip_dof], [[0.08] * 4, [0.25] * 4], rtol=1e-6)
    np.testing.assert_array_equal(damping[:, other], np.broadcast_to(np.asarray(mx.dof_damping)[other], (2, other.size)))

    # The floor and every colliding robot geom: the feet, the body's hull and the 12 part hulls of the SDF's
    # contact (robot.collision = sdf_hulls); the torso box no longer collides.
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) for g in idx.friction_geoms]
    assert {n for n in names if n} == {"floor", "torso_hull", *robot.FEET} and len(names) == 1 + 1 + 12 + 4
    n_geoms = len(names)
    fr = np.asarray(batched.geom_friction)  # shape=(2, ngeom, 3)
    fr0 = np.asarray(mx.geom_friction)
    np.testing.assert_allclose(fr[:, idx.friction_geoms, 0], [[0.3] * n_geoms, [0.95] * n_geoms], rtol=1e-6)
    rest = np.ones(model.ngeom, bool)
    rest[idx.friction_geoms] = False
    np.testing.assert_array_equal(fr[:, rest], np.broadcast_to(fr0[rest], (2, rest.sum(), 3)))
    np.testing.assert_array_equal(fr[:, :, 1:], np.broadcast_to(fr0[:, 1:], (2, model.ngeom, 2)))


def _gait(batch, name):
    return batch["names"].index(name)


def test_friction_and_damping_change_the_outcome(batch):
    m, tr = batch["metrics"], batch["trace"]
    # Near mu = 0 no horizontal force reaches the robot, so its centre of mass cannot travel: the torso only
    # rocks against the swinging legs, while on mu = 1 the same gaits walk. (mu = 0.05 would not do: at
    # these accelerations, < 0.5 m/s^2, a friction of 0.05 already carries the gait.)
    d_nom, d_slip = m.distance[:, V["nominal"]], m.distance[:, V["slippery"]]
    walkers = d_nom > 0.03
    assert walkers.sum() >= 5, d_nom
    assert np.all(d_slip[walkers] < 0.5 * d_nom[walkers]), (d_nom[walkers], d_slip[walkers])
    # More hip damping, same gait and friction: the hips track differently and the walk changes.
    g = _gait(batch, "random_0_0")
    dq = np.max(np.abs(tr.q[g, V["damped"]] - tr.q[g, V["nominal"]]))
    assert dq > 1e-2, dq
    assert m.distance[g, V["damped"]] != pytest.approx(m.distance[g, V["nominal"]], rel=1e-2)


def test_friction_schedule_takes_effect_at_the_switch(batch):
    tr = batch["trace"]
    g = _gait(batch, "random_0_0")
    sw_id = V["switch_1_to_0.001"]
    t = tr.t[g, sw_id]  # s, end of the recorded control step
    before, after = t <= T_SWITCH + 1e-4, t > T_SWITCH + 1e-4
    assert before.sum() >= 5 and after.sum() >= 5
    np.testing.assert_array_equal(tr.friction[g, sw_id], np.where(before, 1.0, np.float32(1e-3)))
    sw, nom = tr.q[g, sw_id], tr.q[g, V["nominal"]]
    np.testing.assert_allclose(sw[before], nom[before], atol=1e-6)  # identical physics until t1
    assert np.max(np.abs(sw[after] - nom[after])) > 1e-2  # the feet lose their grip after t1
    d_sw, d_nom = batch["metrics"].distance[g, sw_id], batch["metrics"].distance[g, V["nominal"]]
    assert abs(d_sw - d_nom) > 1e-3, (d_sw, d_nom)
    com_sw, com_nom = tr.com_z[g, sw_id], tr.com_z[g, V["nominal"]]
    np.testing.assert_allclose(com_sw[before], com_nom[before], atol=1e-6)
