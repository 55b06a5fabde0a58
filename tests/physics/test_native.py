"""The native MuJoCo backend (robot.backend: native): it steps like mj_step, a rollout's result does not
depend on its batch or the thread count, a blow-up is flagged, the rollout's damping, friction and
schedules reach the native models, the FFI handler and the callback give the same bits, and it agrees
with MJX as far as the two physics agree."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_fable import config, genome, physics, robot, rollout
from mjx_fable.physics import native, native_ffi
from mjx_fable.experiments import _enable_x64

# mujoco.rollout starts every call (one control step) with a zero warm start, where a continuous
# mj_step loop warm-starts the solver from the last step; the Newton solver converges to nearly the same
# point either way. Measured: 6e-7 over 0.8 s open loop (docs/physics.md); 1e-5 leaves room for 0.4 s of
# closed loop, while a wrong damping, friction or torque moves the state by 1e-3 or more within 0.1 s.
WARMSTART_ATOL = 1e-5
DURATION = 0.4


@pytest.fixture(scope="module")
def model():
    rc = robot.RobotConfig(backend="native", actuator="direct")  # the replay holds each command (the summed
    # efforts' replay is tests/test_actuator.py's)
    return rc, robot.load_model(rc)


def _keyframe(m):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    return d


def _mj_step_loop(m, ctrl, damping, friction, substeps):
    """Plain float64 mj_step from the keyframe: ctrl (N, 4) held `substeps` steps each, friction (N,)."""
    idx = robot.robot_index(m)
    mm = m.__copy__()
    mm.dof_damping[idx.hip_dof] = damping
    d = _keyframe(mm)
    out = []
    for u, mu in zip(ctrl, friction):
        mm.geom_friction[idx.friction_geoms, 0] = mu
        d.ctrl[:] = u
        for _ in range(substeps):
            mujoco.mj_step(mm, d)
        out.append(d.qpos.copy())
    return np.array(out)


def test_stepper_steps_like_mj_step(model):
    rc, m = model
    stepper = native.Stepper(m, robot.robot_index(m), rc.substeps, threads=2)
    rng = np.random.default_rng(0)
    n, b = 40, 3
    ctrl = rng.uniform(-1.2, 1.2, (n, b, 4))  # U(-1.2, 1.2) N m, inside the motor limit
    damping = np.array([0.08, 0.15, 0.25])
    friction = np.array([0.3, 1.0, robot.MIN_FRICTION])
    bits = np.tile(stepper.x0.view(np.uint32), (b, 1))
    got = []
    for k in range(n):
        bits, qpos, _ = stepper.step(bits, ctrl[k], damping, friction)
        got.append(qpos)
    got = np.stack(got, axis=1)  # (b, n, nq)
    for i in range(b):
        want = _mj_step_loop(m, ctrl[:, i], damping[i], np.full(n, friction[i]), rc.substeps)
        np.testing.assert_allclose(got[i], want, atol=WARMSTART_ATOL, err_msg=f"robot {i}")
    # The robots really differ (damping and friction reached their own models).
    assert np.abs(got[0] - got[1]).max() > 1e-3 and np.abs(got[1] - got[2]).max() > 1e-3


def test_stepper_result_does_not_depend_on_batch_threads_or_order(model):
    rc, m = model
    idx = robot.robot_index(m)
    rng = np.random.default_rng(1)
    b = 6
    ctrl = rng.uniform(-1.5, 1.5, (20, b, 4))
    damping = rng.uniform(0.08, 0.25, b)
    friction = rng.uniform(0.3, 1.0, b)

    def run(threads, order):
        st = native.Stepper(m, idx, rc.substeps, threads=threads)
        bits = np.tile(st.x0.view(np.uint32), (len(order), 1))
        for k in range(20):
            bits, qpos, _ = st.step(bits, ctrl[k][order], damping[order], friction[order])
        out = np.empty((b, m.nq))
        out[order] = qpos
        return out

    one = run(1, np.arange(b))
    np.testing.assert_array_equal(run(2, np.arange(b)), one)
    np.testing.assert_array_equal(run(2, rng.permutation(b)), one)
    np.testing.assert_array_equal(run(1, np.array([4]))[4], one[4])  # alone in its batch


def test_a_reset_by_native_mujoco_becomes_nan(model):
    rc, m = model
    stepper = native.Stepper(m, robot.robot_index(m), rc.substeps, threads=1)
    x = np.tile(stepper.x0, (4, 1))
    x[1, 1 + m.nq:1 + m.nq + m.nv] = 1e20  # a velocity MuJoCo refuses: it resets that robot to qpos0, warning only
    damping = np.array([0.15, 0.15, np.nan, 0.15])  # native MuJoCo would skip a NaN damping
    ctrl = np.zeros((4, 4))
    ctrl[3, 0] = np.inf  # and zero a non-finite control
    bits, qpos, qvel = stepper.step(x.view(np.uint32), ctrl, damping, np.ones(4))
    assert np.all(np.isfinite(qpos[0])) and np.all(np.isnan(qpos[1:])) and np.all(np.isnan(qvel[1:]))
    # It stays invalid: the NaN state goes on as NaN.
    _, qpos2, _ = stepper.step(bits, np.zeros((4, 4)), np.full(4, 0.15), np.ones(4))
    assert np.all(np.isfinite(qpos2[0])) and np.all(np.isnan(qpos2[1:]))


def _gait(x64: bool):
    gspec = genome.genome_spec(evolve_pid=True)
    z0 = jnp.asarray(genome.initial_search(gspec), jnp.float64 if x64 else jnp.float32)
    c, p = genome.decode(gspec, genome.to_physical(gspec, z0), fixed_pid=genome.FIXED_PID, coupling=5.0, gamma=4.0)
    return rollout.Params(cpg=c, pid=p)


def test_native_rollout_replays_in_mj_step_with_its_damping_and_friction_schedule(model):
    """The rollout's traced torques, replayed in a plain mj_step loop with the variant's damping and its
    friction at every step, give the rollout's own trajectory: the backend steps what the controller said,
    on the robot and the ground the variant describes."""
    rc, m = model
    with _enable_x64(True):
        spec = rollout.for_call(rollout.make_spec(rc, rollout.RolloutConfig(duration=DURATION, trace_every=1), m), 1)
        v = robot.make_variant(0.25, 0.05, ((0.0, 1.0), (0.2, 0.0)))
        met, tr = jax.block_until_ready(jax.jit(lambda k: rollout.rollout(spec, None, v, _gait(True), k))(jax.random.key(3)))
        torque, friction, qpos = (np.asarray(a, np.float64) for a in (tr.torque, tr.friction, tr.qpos))
    assert not bool(met.invalid)
    k_switch = int(round(0.2 / rc.control_period))  # the schedule switches at 0.2 s
    np.testing.assert_allclose(friction[:k_switch], 1.0)
    np.testing.assert_allclose(friction[k_switch:], robot.MIN_FRICTION)
    want = _mj_step_loop(m, torque, 0.25, friction, rc.substeps)
    np.testing.assert_allclose(qpos, want, atol=WARMSTART_ATOL)
    # Not vacuous: the nominal damping and constant friction give another trajectory.
    other = _mj_step_loop(m, torque, 0.15, np.ones_like(friction), rc.substeps)
    assert np.abs(other - qpos).max() > 100 * WARMSTART_ATOL


# MJX against native MuJoCo on the Table 1 gait, 1 s closed loop, no noise: docs/physics.md measured the
# open-loop physics to differ by 1.5e-3 m and 1e-2 rad, and this gait's distance by 1.5 % over 5 s.
# The closed loop feeds the difference back through the PID, so the tolerances are 3x those.
PARITY_DISTANCE_RTOL = 0.05
PARITY_HIP_ATOL = 0.03  # rad, max over the hips and the run (the hips swing +-0.5 rad)


def test_mjx_and_native_backends_agree_on_the_table1_gait():
    out = {}
    for backend in ("mjx", "native"):
        rc = robot.RobotConfig(backend=backend)
        m = robot.load_model(rc)
        spec = rollout.for_call(rollout.make_spec(rc, rollout.RolloutConfig(duration=1.0, trace_every=5), m), 1)
        v = robot.make_variant()
        mx = robot.apply_variant(mjx.put_model(m), spec.index, v)
        met, tr = jax.jit(lambda k: rollout.rollout(spec, mx, v, _gait(False), k))(jax.random.key(0))
        out[backend] = (float(met.distance), np.asarray(tr.q), float(met.rmse))
    (d_mjx, q_mjx, e_mjx), (d_nat, q_nat, e_nat) = out["mjx"], out["native"]
    assert d_mjx > 0.005  # it walks
    np.testing.assert_allclose(d_nat, d_mjx, rtol=PARITY_DISTANCE_RTOL)
    np.testing.assert_allclose(q_nat, q_mjx, atol=PARITY_HIP_ATOL)
    np.testing.assert_allclose(e_nat, e_mjx, rtol=PARITY_DISTANCE_RTOL)
    assert np.abs(q_mjx).max() > 10 * PARITY_HIP_ATOL


def test_backend_resolution_and_config():
    assert jax.default_backend() == "cpu"
    assert physics.resolve("auto", 10) == "native"
    assert physics.resolve("auto", 10, sharded=True) == "mjx"
    assert physics.resolve("mjx", 10) == "mjx"
    assert config.load(None, ["robot.backend=native"]).robot.backend == "native"
    with pytest.raises(config.ConfigError, match="robot.backend"):
        config.load(None, ["robot.backend=gpu"])


needs_ffi = pytest.mark.skipif(native_ffi.library() is None, reason=f"no native FFI handler: {native_ffi.reason()}")


def _both(m, substeps):
    """The native engine of model m crossing by the FFI handler, and by pure_callback."""
    idx = robot.robot_index(m)
    return {name: native.Engine(native.Stepper(m, idx, substeps, ffi=ffi)) for name, ffi in
            (("ffi", True), ("callback", False))}


def _same_bits(a, b, what):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), what


@needs_ffi
@pytest.mark.parametrize("actuator", ["direct", "gazebo_effort"])
def test_the_ffi_handler_gives_the_callbacks_rollouts_bit_for_bit(actuator):
    """Four rollouts (dampings and friction schedules of their own, one NaN damping) crossing by the FFI
    handler and by pure_callback: the same metrics and traced states, bit for bit, with the torque held
    over the substeps (direct) or one row per substep (gazebo_effort)."""
    rc = robot.RobotConfig(backend="native", actuator=actuator)
    m = robot.load_model(rc)
    spec = rollout.for_call(rollout.make_spec(rc, rollout.RolloutConfig(duration=0.3, trace_every=1), m), 1)
    vs = [robot.make_variant(d, 0.05, ((0.0, 1.0), (0.1 * (i + 1), 0.3 * i)))
          for i, d in enumerate([0.08, 0.15, 0.2, 0.25])]
    vs[2] = vs[2]._replace(hip_damping=vs[2].hip_damping * np.nan)  # a poisoned robot (make_variant refuses NaN)
    variants = jax.tree.map(lambda *a: jnp.stack(a), *vs)
    keys = jax.random.split(jax.random.key(2), 4)
    out, text = {}, {}
    for name, engine in _both(m, rc.substeps).items():
        s = dataclasses.replace(spec, engines={"native": engine})
        f = jax.jit(jax.vmap(lambda v, k: rollout.rollout(s, None, v, _gait(False), k)))
        text[name] = f.lower(variants, keys).as_text()
        out[name] = jax.block_until_ready(f(variants, keys))
    assert native_ffi.TARGET in text["ffi"] and native_ffi.TARGET not in text["callback"]
    for path, a, b in zip(jax.tree_util.tree_flatten_with_path(out["ffi"])[0], jax.tree.leaves(out["ffi"]),
                          jax.tree.leaves(out["callback"])):
        _same_bits(a, b, jax.tree_util.keystr(path[0]))
    met = out["ffi"][0]
    assert np.asarray(met.invalid).tolist() == [False, False, True, False]
    assert np.all(np.asarray(met.distance)[[0, 1, 3]] > 0)


@needs_ffi
@pytest.mark.parametrize("x64", [False, True])
def test_the_ffi_handler_flags_blow_ups_like_the_callback(model, x64):
    """A velocity MuJoCo refuses (it resets the robot), a NaN damping and an infinite torque give NaN
    states through the handler as through the callback, and the next step keeps them NaN; the healthy
    robot steps to the same bits (float32 and float64 rollouts)."""
    rc, m = model
    engines = _both(m, rc.substeps)
    st = engines["callback"].stepper
    x = np.tile(st.x0, (4, 1))
    x[1, 1 + m.nq:1 + m.nq + m.nv] = 1e20
    damping = np.array([0.15, 0.15, np.nan, 0.15])
    torque = np.zeros((4, 4))
    torque[3, 0] = np.inf
    with _enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        state = native.NativeState(bits=jnp.asarray(x.view(np.uint32)), qpos=jnp.asarray(x[:, 1:1 + m.nq], dtype),
                                   qvel=jnp.asarray(x[:, 1 + m.nq:1 + m.nq + m.nv], dtype))
        got = {}
        for name, engine in engines.items():
            f = jax.jit(jax.vmap(engine.step))
            s1 = f(state, jnp.asarray(torque, dtype), jnp.asarray(damping, dtype), jnp.ones(4, dtype))
            s2 = f(s1, jnp.zeros((4, 4), dtype), jnp.full(4, 0.15, dtype), jnp.ones(4, dtype))
            got[name] = jax.block_until_ready((s1, s2))
    for a, b in zip(jax.tree.leaves(got["ffi"]), jax.tree.leaves(got["callback"])):
        _same_bits(a, b, "state")
    for s in got["ffi"]:
        q = np.asarray(s.qpos)
        assert np.all(np.isfinite(q[0])) and np.all(np.isnan(q[1:])) and q.dtype == dtype


def test_the_ffi_key_names_the_model_substeps_and_threads(model):
    """The key a compiled program names finds the same physics in any process: it follows the model's
    bytes, the indices, the substeps and the thread count, and nothing else."""
    rc, m = model
    idx = robot.robot_index(m)
    key = native_ffi.stepper_key(m, idx.hip_dof, idx.friction_geoms, rc.substeps, 2)
    assert key == native_ffi.stepper_key(robot.load_model(rc), idx.hip_dof, idx.friction_geoms, rc.substeps, 2)
    other = robot.load_model(rc)
    other.dof_damping[idx.hip_dof] = 0.3
    assert 0 <= key < 2**63
    assert len({key, native_ffi.stepper_key(other, idx.hip_dof, idx.friction_geoms, rc.substeps, 2),
                native_ffi.stepper_key(m, idx.hip_dof, idx.friction_geoms, rc.substeps + 1, 2),
                native_ffi.stepper_key(m, idx.hip_dof, idx.friction_geoms, rc.substeps, 1)}) == 4
