"""Rollout and batched evaluation: vmap equals a loop, no recompilation, variants change what they
should, metrics and traces are what they claim."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_fable import config, control, evolve, genome, physics, robot, rollout

from mjx_fable import problem as problem_lib
from mjx_fable.control import pid

DT = 0.01  # s, the control period these tests are written for (pinned: the default is 20 ms)
DURATION = 0.4  # s: 40 control steps, enough for the legs to move and the noise to matter
# The vmap-vs-loop comparison runs in float64: batched and single rollouts run the same operations in
# another layout, so they differ by rounding only, which the contact solver amplifies (in float32 it
# reaches 2e-4 rad within 40 steps); in float64 that leaves them equal to ~1e-9.
ATOL_X64 = 1e-8
TRACE_EVERY = 1  # every control step: the RMSE test recomputes the metric from the trace
SATURATING_KP = 50.0  # N m/rad: 0.1 rad of error already asks for 5 N m, over 3x the 1.56 N m limit
SWITCH = 0.27  # s; k * dt rounds below 0.27 in float32 at k = 27, the step it must apply from


BACKENDS = ("mjx", "native")  # every test below runs on both physics backends


def _setup(x64: bool, backend: str):
    # MJX collides the feet alone here: it compiles the SDF's 13 convex hulls slowly on a CPU (these tests
    # took 1-2 min each with them), and what they test is the rollout's bookkeeping, not the contact.
    rc = robot.RobotConfig(backend=backend, control_period=DT, **({"collision": "feet"} if backend == "mjx" else {}))
    m = robot.load_model(rc)
    spec = rollout.for_call(rollout.make_spec(rc, rollout.RolloutConfig(duration=DURATION, trace_every=TRACE_EVERY), m), 1)
    mx = mjx.put_model(m)
    gspec = genome.genome_spec(evolve_pid=True)
    z0 = jnp.asarray(genome.initial_search(gspec), jnp.float64 if x64 else jnp.float32)
    z = jnp.stack([z0, jnp.clip(z0 + 0.15, 0, 1), z0, z0])  # individual 2 repeats individual 0

    def decode(zi):
        c, p = genome.decode(gspec, genome.to_physical(gspec, zi), fixed_pid=genome.FIXED_PID,
                             coupling=5.0, gamma=4.0)
        return rollout.Params(cpg=c, pid=p)

    params = jax.vmap(decode)(z)
    # Individual 3: individual 0's gait with saturating gains (u_fb far beyond the motor limit).
    params = params._replace(pid=params.pid._replace(kp=params.pid.kp.at[3].set(SATURATING_KP)))
    variants = robot.stack_variants([
        robot.make_variant(0.15, 0.0, ((0.0, 1.0), (SWITCH, 1.0))),
        robot.make_variant(0.25, 0.10, ((0.0, 0.3), (SWITCH, 0.0))),
    ])
    model_b, in_axes = robot.batch_model(mx, spec.index, variants)
    evaluate = rollout.make_evaluate(spec, in_axes)
    key = jax.random.key(7)
    metrics, trace = evaluate(model_b, variants, params, key)
    return dict(spec=spec, mx=mx, params=params, variants=variants, model_b=model_b,
                evaluate=evaluate, key=key, metrics=metrics, trace=trace)


@pytest.fixture(scope="module", params=BACKENDS)
def setup(request):
    return _setup(x64=False, backend=request.param)


@pytest.mark.parametrize("backend", BACKENDS)
def test_vmap_equals_loop_of_single_rollouts(backend):
    with jax.enable_x64(True):
        s = _setup(x64=True, backend=backend)
        assert s["metrics"].rmse.dtype == jnp.float64
        _compare_with_single_rollouts(s)


def _compare_with_single_rollouts(s):
    single = jax.jit(lambda m, v, p, k: rollout.rollout(s["spec"], m, v, p, k))
    keys = jax.random.split(s["key"], 2)  # the evaluator's per-variant keys
    for i in range(3):
        for j in range(2):
            v = jax.tree.map(lambda a: a[j], s["variants"])
            p = jax.tree.map(lambda a: a[i], s["params"])
            m = robot.apply_variant(s["mx"], s["spec"].index, v)
            met, tr = single(m, v, p, keys[j])
            for name in ("distance", "rmse", "mean_abs_torque", "min_up"):
                np.testing.assert_allclose(getattr(met, name), getattr(s["metrics"], name)[i, j], atol=ATOL_X64,
                                           err_msg=f"{name} individual {i} variant {j}")
            np.testing.assert_allclose(tr.q, s["trace"].q[i, j], atol=ATOL_X64)


def test_second_call_does_not_recompile(setup):
    s = setup
    before = s["evaluate"]._cache_size()
    params2 = jax.tree.map(lambda a: a * 1.01, s["params"])
    jax.block_until_ready(s["evaluate"](s["model_b"], s["variants"], params2, jax.random.key(1)))
    assert s["evaluate"]._cache_size() == before == 1


def test_metrics_and_trace_shapes_and_sanity(setup):
    met, tr = setup["metrics"], setup["trace"]
    assert met.distance.shape == (4, 2) and met.rmse_legs.shape == (4, 2, 4)
    n_records = int(round(DURATION / DT)) // TRACE_EVERY
    assert tr.q.shape == (4, 2, n_records, 4) and tr.com_z.shape == (4, 2, n_records)
    np.testing.assert_allclose(tr.t[0, 0], DT * TRACE_EVERY * np.arange(1, n_records + 1), atol=1e-5)
    assert not bool(jnp.any(met.invalid))
    assert bool(jnp.all(met.rmse > 0)) and bool(jnp.all(met.distance >= 0))
    # The whole-run distance is the torso's xy displacement from the keyframe to the last state.
    xy0 = np.asarray(setup["spec"].data0.qpos[:2])
    np.testing.assert_allclose(met.distance, np.linalg.norm(np.asarray(tr.xy[:, :, -1]) - xy0, axis=-1), atol=1e-6)
    # The reference is clipped to the joint range before the PID sees it.
    assert float(jnp.max(jnp.abs(tr.theta_ref))) <= np.pi / 2 + 1e-6


def test_friction_schedule_switches_at_its_step(setup):
    fr = np.asarray(setup["trace"].friction[0])  # (V, records); a record is the last step of its block
    k_switch = int(round(SWITCH / DT))
    record_steps = TRACE_EVERY * np.arange(1, fr.shape[-1] + 1) - 1  # 0-based step of each record
    before, after = record_steps < k_switch, record_steps >= k_switch
    assert record_steps[after][0] == k_switch  # the switch step itself is recorded
    np.testing.assert_allclose(fr[1, before], 0.3)
    np.testing.assert_allclose(fr[1, after], robot.MIN_FRICTION, rtol=1e-6)  # 0, floored for MJX
    np.testing.assert_allclose(fr[0], 1.0)


def test_variants_change_outcome_and_noise_is_common(setup):
    s = setup
    met = s["metrics"]
    # Common random numbers: a repeated individual meets the same noise draws on the noisy variant.
    np.testing.assert_array_equal(met.rmse[2], met.rmse[0])
    np.testing.assert_array_equal(met.distance[2], met.distance[0])
    # Individuals differ, variants differ.
    assert abs(float(met.rmse[0, 0] - met.rmse[1, 0])) > 1e-4
    assert abs(float(met.rmse[0, 0] - met.rmse[0, 1])) > 1e-4
    # Noise only on the noisy variant: a new key changes variant 1 but not the noise-free variant 0.
    met2, _ = s["evaluate"](s["model_b"], s["variants"], s["params"], jax.random.key(8))
    np.testing.assert_allclose(met2.rmse[:, 0], met.rmse[:, 0], atol=1e-6)
    assert float(jnp.max(jnp.abs(met2.rmse[:, 1] - met.rmse[:, 1]))) > 1e-5


def test_window_distance_uses_the_window(setup):
    s = setup
    rc = s["spec"].robot_cfg
    cfg = rollout.RolloutConfig(duration=DURATION, window_start=0.1, window_end=0.3)
    spec = rollout.for_call(rollout.make_spec(rc, cfg, robot.load_model(rc)), 1)
    assert spec.window == (10, 30) and spec.n_steps == 40
    v = jax.tree.map(lambda a: a[1], s["variants"])
    p = jax.tree.map(lambda a: a[0], s["params"])
    m = robot.apply_variant(s["mx"], spec.index, v)
    key = jax.random.split(s["key"], 2)[1]
    met, trace = jax.jit(lambda k: rollout.rollout(spec, m, v, p, k))(key)
    assert trace is None  # no trace asked for: nothing per step is kept
    # The window's displacement is the torso's xy after step 30 minus after step 10, read from the
    # trace of the same rollout (same individual, variant and noise key) evaluated with a trace. The
    # two are different XLA programs, so in float32 their rounding differs and the contacts amplify it
    # (below); in float64 they agree to rounding, so the check is exact in substance.
    from mjx_fable.experiments import _enable_x64

    with _enable_x64(True):
        to64 = lambda t: jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if jnp.issubdtype(a.dtype, jnp.floating) else a, t)  # noqa: E731
        m64, v64, p64 = to64(m), to64(v), to64(p)
        traced = rollout.for_call(rollout.make_spec(rc, rollout.RolloutConfig(duration=DURATION, window_start=0.1, window_end=0.3,
                                                            trace_every=TRACE_EVERY), robot.load_model(rc)), 1)
        met64, _ = jax.jit(lambda k: rollout.rollout(rollout.for_call(rollout.make_spec(rc, cfg, robot.load_model(rc)), 1), m64, v64, p64, k))(key)
        _, tr64 = jax.jit(lambda k: rollout.rollout(traced, m64, v64, p64, k))(key)
    xy = np.asarray(tr64.xy)  # records after steps 1, 2, ..., 40
    expected = np.linalg.norm(xy[30 // TRACE_EVERY - 1] - xy[10 // TRACE_EVERY - 1])
    np.testing.assert_allclose(float(met64.distance), expected, rtol=0, atol=1e-9)
    # float32: the same walk, roughly (1.7 % seen with the command held, 7.9 % with the summed efforts over 0.4 s)
    np.testing.assert_allclose(float(met.distance), expected, rtol=0.12)
    with pytest.raises(ValueError, match="window_start"):
        rollout.RolloutConfig(duration=1.0, window_start=2.0)
    with pytest.raises(ValueError, match="trace_every"):
        rollout.make_spec(rc, rollout.RolloutConfig(duration=0.3, trace_every=7), m)


def test_friction_schedule_lookup():
    v = robot.make_variant(friction=((0.0, 1.0), (50.0, 0.0), (100.0, 0.5)))
    got = [float(robot.friction_at(v, jnp.float32(t))) for t in (0.0, 49.99, 50.0, 99.0, 100.0, 120.0)]
    assert got == [1.0, 1.0, 0.0, 0.0, 0.5, 0.5]
    with pytest.raises(ValueError, match="friction schedule"):
        robot.make_variant(friction=((1.0, 1.0),))


def test_rmse_is_that_of_the_traced_reference_and_angle_after_each_step(setup):
    # Independent definition: the trace (every control step) holds theta_ref for the end of step k and the
    # true angle read after step k's physics; the metric must be exactly their RMSE over the whole run.
    tr, met = setup["trace"], setup["metrics"]
    err = np.asarray(tr.theta_ref, np.float64) - np.asarray(tr.q, np.float64)  # (P, V, N, 4)
    np.testing.assert_allclose(met.rmse_legs, np.sqrt(np.mean(err**2, axis=2)), rtol=1e-5)
    np.testing.assert_allclose(met.rmse, np.sqrt(np.mean(err**2, axis=(2, 3))), rtol=1e-5)


def test_torque_is_clipped_to_the_motor_limit(setup):
    tr, met = setup["trace"], setup["metrics"]
    assert float(jnp.max(jnp.abs(tr.u_fb[3]))) > 3 * robot.MOTOR_LIMIT  # the PID asks for far more
    assert float(jnp.max(jnp.abs(tr.torque))) <= robot.MOTOR_LIMIT
    np.testing.assert_allclose(np.abs(np.asarray(tr.torque[3])).max(), robot.MOTOR_LIMIT, rtol=1e-6)
    assert float(jnp.max(met.mean_abs_torque)) <= robot.MOTOR_LIMIT
    # mean_abs_torque is the mean over hips and steps of the applied (clipped) torque
    np.testing.assert_allclose(met.mean_abs_torque, np.mean(np.abs(np.asarray(tr.torque)), axis=(2, 3)), rtol=1e-5)


def test_exploded_rollout_is_flagged_alone_and_scores_zero(setup):
    s = setup
    # An absurd variant: a hip damping of -1e3 N m s/rad pumps energy into the legs until the state explodes.
    bad = s["variants"]._replace(hip_damping=s["variants"].hip_damping.at[1].set(-1e3))
    model_bad, _ = robot.batch_model(s["mx"], s["spec"].index, bad)
    met, _ = s["evaluate"](model_bad, bad, s["params"], s["key"])
    assert bool(jnp.all(met.invalid[:, 1])) and not bool(jnp.any(met.invalid[:, 0]))
    np.testing.assert_array_equal(met.distance[:, 1], 0.0)
    np.testing.assert_array_equal(met.forward[:, 1], 0.0)
    # The other variant of the same batch is untouched, bit for bit (same shapes, same keys).
    for name in ("distance", "rmse", "mean_abs_torque", "min_up"):
        np.testing.assert_array_equal(getattr(met, name)[:, 0], getattr(s["metrics"], name)[:, 0], err_msg=name)


def test_encoder_noise_never_reaches_the_true_state(setup):
    # Zero gains: the command is 0 whatever the encoder reads, so the true trajectory must not depend on
    # the noise level. Noise written into the state (instead of into q_meas only) would break this.
    s = setup
    zero = jnp.zeros_like(s["params"].pid.kp)
    params = s["params"]._replace(pid=rollout.pid.PIDParams(kp=zero, ki=zero, kd=zero))
    schedule = ((0.0, 1.0), (SWITCH, 1.0))
    variants = robot.stack_variants([robot.make_variant(0.15, 0.0, schedule), robot.make_variant(0.15, 0.5, schedule)])
    model_b, _ = robot.batch_model(s["mx"], s["spec"].index, variants)
    met, tr = s["evaluate"](model_b, variants, params, s["key"])
    assert float(jnp.max(jnp.abs(tr.u_fb))) == 0.0
    np.testing.assert_array_equal(tr.q[:, 0], tr.q[:, 1])
    np.testing.assert_array_equal(tr.xy[:, 0], tr.xy[:, 1])
    np.testing.assert_array_equal(tr.com_z[:, 0], tr.com_z[:, 1])
    # Unpowered, the hips only settle (~2e-5 rad in 0.4 s under MJX, ~1e-15 under native MuJoCo), but the
    # noise (0.5 |q| eps) would still move them by about half that, which the bit-equality asserted sees:
    # the check is not vacuous as long as q is not exactly 0.
    assert float(jnp.max(jnp.abs(tr.q))) > 0.0


def test_pid_controller_carries_no_cerebellum(setup):
    """Under `pid` (the default) the controller's state is the PID's alone, and the cerebellum's
    outputs in the trace are zeros (documented in controller.py)."""
    assert setup["spec"].controller.name == "pid"
    assert isinstance(setup["spec"].controller.init(jnp.float32), pid.PIDState)
    tr, met = setup["trace"], setup["metrics"]
    assert not np.any(np.asarray(tr.u_lwpr)) and not np.any(np.asarray(tr.u_pl)) and not np.any(np.asarray(tr.n_rfs))
    np.testing.assert_allclose(met.share, np.broadcast_to([1.0, 0.0, 0.0], met.share.shape), atol=1e-6)
    np.testing.assert_allclose(tr.share[..., 0], 1.0, atol=1e-6)
    # The RMSE window defaults to min(20 s, duration / 2); its error is part of the whole run's.
    assert setup["spec"].rmse_window_start == int(round(DURATION / 2 / DT))
    assert np.all(np.asarray(met.rmse_window) > 0)


def test_build_problem_passes_the_controller_and_its_config():
    cfg = config.load(None, ["rollout.controller=pid+cerebellum", "cerebellum.max_rfs=7", "rollout.duration=0.1"])
    problem = problem_lib.build_problem(cfg)
    ctrl = problem.spec.controller
    assert ctrl.name == "pid+cerebellum"
    state = ctrl.init(jnp.float32)
    assert state.cerebellum.r.shape == (4, 7)  # four legs, K from the config
    with pytest.raises(ValueError, match="rollout.controller"):
        control.make("mpc")


def test_rmse_window_is_that_of_the_traced_steps_from_the_window_start(setup):
    # The trace holds every control step: record k is step k (0-based), so the after-learning window is
    # records k_rmse .. N-1 and its RMSE is recomputed here from theta_ref and q alone.
    tr, met = setup["trace"], setup["metrics"]
    k_rmse = setup["spec"].rmse_window_start
    assert 0 < k_rmse < tr.q.shape[2]  # a proper part of the run, so a wrong step count changes the value
    np.testing.assert_allclose(np.asarray(tr.t[0, 0, k_rmse]), (k_rmse + 1) * DT, rtol=1e-6)
    err = np.asarray(tr.theta_ref, np.float64)[:, :, k_rmse:] - np.asarray(tr.q, np.float64)[:, :, k_rmse:]
    np.testing.assert_allclose(met.rmse_window, np.sqrt(np.mean(err**2, axis=(2, 3))), rtol=1e-5)


def test_forward_is_the_signed_x_displacement_of_the_traced_torso(setup):
    # Independent of the metric's code: the keyframe's xy and the traced xy after the last step.
    tr, met = setup["trace"], setup["metrics"]
    disp = np.asarray(tr.xy[:, :, -1], np.float64) - np.asarray(setup["spec"].data0.qpos[:2], np.float64)
    np.testing.assert_allclose(met.forward, disp[..., 0], rtol=0, atol=1e-6)
    # Not vacuous: some rollouts drift sideways or walk backwards, so x alone differs from |xy|.
    assert np.max(np.abs(np.abs(disp[..., 0]) - np.linalg.norm(disp, axis=-1))) > 1e-4


def _started_turned(quat):
    """Table 1's initial gait on the nominal robot, native physics, started from the keyframe with the
    torso's orientation replaced by the unit quaternion `quat` (w, x, y, z): (metrics, trace of every step)."""
    # native: compiles in ~1 s (the model is a host callback). The robot before issue 25 (feet, Table 1's
    # sides, the command held), on which this gait walks forward from the keyframe.
    rc = robot.RobotConfig(backend="native", collision="feet", leg_order="table1", actuator="direct")
    m = robot.load_model(rc)
    m.key_qpos[0, 3:7] = quat
    spec = rollout.for_call(rollout.make_spec(rc, rollout.RolloutConfig(duration=DURATION, trace_every=TRACE_EVERY), m), 1)
    gspec = genome.genome_spec(evolve_pid=True)
    c, p = genome.decode(gspec, genome.to_physical(gspec, jnp.asarray(genome.initial_search(gspec))),
                         fixed_pid=genome.FIXED_PID, coupling=5.0, gamma=4.0)
    v = robot.make_variant(0.15, 0.0, ((0.0, 1.0),))
    mv = robot.apply_variant(mjx.put_model(m), spec.index, v)
    met, tr = jax.jit(lambda k: rollout.rollout(spec, mv, v, rollout.Params(c, p), k))(jax.random.key(0))
    return jax.device_get(met), jax.device_get(tr), np.asarray(spec.data0.qpos)


def _torso_up_z(qpos):
    """z-component of the torso's up axis (third column of its rotation matrix), by MuJoCo's own
    quaternion-to-matrix conversion, for every record: qpos (..., nq) -> (...)."""
    flat = np.asarray(qpos, np.float64).reshape(-1, qpos.shape[-1])
    out = np.empty(flat.shape[0])
    mat = np.empty(9)
    for i, q in enumerate(flat):
        mujoco.mju_quat2Mat(mat, q[3:7] / np.linalg.norm(q[3:7]))
        out[i] = mat[8]
    return out.reshape(qpos.shape[:-1])


def test_fallen_is_read_from_the_torso_orientation_in_the_trace(setup):
    tr, met = setup["trace"], setup["metrics"]
    up = _torso_up_z(tr.qpos)  # (P, V, N)
    np.testing.assert_allclose(met.min_up, np.minimum(1.0, up.min(axis=2)), atol=1e-5)
    np.testing.assert_array_equal(met.fallen, up.min(axis=2) < 0.0)
    # Both cases occur: on the default robot (the summed-effort actuator) one of these gaits flips within
    # 0.4 s of the standing keyframe, the others stay upright.
    assert np.any(met.fallen) and not np.all(met.fallen)


def test_a_robot_started_upside_down_has_fallen():
    # 180 degrees about x: the torso's up axis points down from the first step on; the rollout stays valid.
    met_f, tr_f, _ = _started_turned([0.0, 1.0, 0.0, 0.0])
    assert bool(met_f.fallen) and not bool(met_f.invalid)
    assert float(_torso_up_z(tr_f.qpos).min()) < -0.9 and float(met_f.min_up) < -0.9


def test_a_robot_turned_round_walks_a_negative_forward_distance():
    # Turned 180 degrees about z, the same gait walks towards -x: forward is the signed x displacement
    # (negative here), distance its |xy| (positive); both read from the trace's torso position.
    met, tr, qpos0 = _started_turned([0.0, 0.0, 0.0, 1.0])
    disp = np.asarray(tr.xy[-1], np.float64) - qpos0[:2]
    assert disp[0] < -0.01 and not bool(met.invalid)
    np.testing.assert_allclose(float(met.forward), disp[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(float(met.distance), np.linalg.norm(disp), rtol=0, atol=1e-6)


def test_distance_until_fall_is_read_from_the_trace_at_the_first_flip():
    """evolve.fitness_fall's metric: the window's displacement up to the control step on which the torso
    first flipped, recomputed from the traced torso position and orientation. The adapt-after-evo winner of
    the committed paper-scale study flips within about 2 s on the nominal robot under main's loop before
    issue 17 (measured 2.07 s); 3 s of it cover the fall."""
    import json
    from pathlib import Path

    from mjx_fable.control import cerebellum

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "reproduce_paper_cpu_native" / "select" / "winners.json"
    params17 = json.loads(path.read_text())["winners"][0]["params"]
    # The robot this gait was evolved on (before issue 25: feet, Table 1's sides, the command held).
    rc = robot.RobotConfig(control_period=DT, collision="feet", leg_order="table1", actuator="direct")
    rcfg = rollout.RolloutConfig(duration=3.0, controller="pid+cerebellum", trace_every=1, window_start=1.0)
    m = robot.load_model(rc)
    # The loop main had before issue 17 (docs/fidelity.md "old"), under which this gait flips at 2.1 s.
    old = cerebellum.CerebellumConfig(max_rfs=32, update_D=True, lwpr_target="clipped", purkinje_order="before",
                                      purkinje_fields="all", purkinje_leak=0.0, lwpr_inputs="measured",
                                      output_ramp=0.0)
    spec = rollout.for_call(rollout.make_spec(rc, rcfg, m, old), 1)
    g17 = genome.genome_spec(evolve_pid=True)
    c, p = genome.decode(g17, jnp.asarray(genome.from_dict(g17, params17), jnp.float32), fixed_pid=genome.FIXED_PID,
                         coupling=rcfg.coupling, gamma=rcfg.gamma)
    v = robot.make_variant()
    met, tr = jax.jit(lambda: rollout.rollout(spec, robot.apply_variant(mjx.put_model(m), spec.index, v), v,
                                              rollout.Params(c, p), jax.random.key(0)))()
    up = _torso_up_z(np.asarray(tr.qpos))  # record i: the state after control step i + 1
    assert up.min() < 0.0  # the premise: it flips
    first = int(np.argmax(up < 0.0))
    k_start = int(round(1.0 / rc.control_period))
    assert first + 1 > k_start  # after the window opened
    xy = np.asarray(tr.xy, np.float64)
    want = np.linalg.norm(xy[first] - xy[k_start - 1])
    np.testing.assert_allclose(float(met.distance_until_fall), want, atol=1e-6)
    np.testing.assert_allclose(float(met.distance), np.linalg.norm(xy[-1] - xy[k_start - 1]), atol=1e-6)
    assert abs(float(met.distance) - want) > 1e-3  # the two metrics differ here: a wrong one cannot pass


def test_fitness_fall_scores_a_fallen_rollout_by_its_distance_until_the_fall():
    zeros = jnp.zeros((2, 3))
    metrics = rollout.Metrics(*([None] * len(rollout.Metrics._fields)))._replace(
        distance=jnp.asarray([[1.0, 2.0, 3.0], [2.0, 2.0, 2.0]]),
        distance_until_fall=jnp.asarray([[1.0, 0.5, 3.0], [2.0, 2.0, 2.0]]),
        invalid=zeros.astype(bool))
    _, plain, _ = evolve._fitness(metrics, config.EvolveConfig(fitness_fall="ignore"))
    _, until, _ = evolve._fitness(metrics, config.EvolveConfig(fitness_fall="until_fall"))
    assert config.EvolveConfig().fitness_fall == "until_fall"  # the default since issue 25
    np.testing.assert_allclose(plain, [2.0, 2.0])
    np.testing.assert_allclose(until, [1.5, 2.0])
    with pytest.raises(config.ConfigError, match="evolve.fitness_fall"):
        config.load(overrides=["evolve.fitness_fall=penalty"])


def _one_rollout(rcfg, controller=None):
    """One rollout of the initial genome on the nominal robot (native, 20 ms), optionally with another
    controller in the spec."""
    rc = robot.RobotConfig()
    m = robot.load_model(rc)
    spec = rollout.for_call(rollout.make_spec(rc, rcfg, m), 1)
    if controller is not None:
        spec = dataclasses.replace(spec, controller=controller)
    gspec = genome.genome_spec(evolve_pid=True)
    x = jnp.asarray(genome.to_physical(gspec, genome.initial_search(gspec)))
    c, p = genome.decode(gspec, x, fixed_pid=genome.FIXED_PID, coupling=rcfg.coupling, gamma=rcfg.gamma)
    v = robot.make_variant()
    met, tr = jax.jit(lambda: rollout.rollout(spec, robot.apply_variant(mjx.put_model(m), spec.index, v), v,
                                              rollout.Params(c, p), jax.random.key(0)))()
    return jax.tree.map(np.asarray, (met, tr))


def test_distance_until_fall_of_a_robot_that_never_falls_is_its_window_distance():
    """A rollout that never flips scores its whole window: distance_until_fall == distance, both measured
    from the window's start (not the rollout's), here 0.2 s in."""
    met, tr = _one_rollout(rollout.RolloutConfig(duration=0.6, window_start=0.2, trace_every=1))
    assert not met.fallen and float(met.min_up) > 0.5  # the premise: upright throughout
    xy = np.asarray(tr.xy, np.float64)
    k_start = int(round(0.2 / robot.RobotConfig().control_period))
    window = np.linalg.norm(xy[-1] - xy[k_start - 1])
    assert float(met.distance_until_fall) == float(met.distance)
    np.testing.assert_allclose(float(met.distance_until_fall), window, atol=1e-6)
    assert abs(np.linalg.norm(xy[-1] - tr.qpos[0, :2]) - window) > 1e-4  # from the rollout's start it would differ


def test_quantile_fitness_reads_the_distance_until_the_fall_too():
    metrics = rollout.Metrics(*([None] * len(rollout.Metrics._fields)))._replace(
        distance=jnp.asarray([[1.0, 2.0, 3.0, 4.0]]), distance_until_fall=jnp.asarray([[0.1, 2.0, 0.3, 4.0]]),
        invalid=jnp.zeros((1, 4), bool))
    q = config.EvolveConfig(fitness="quantile", fitness_quantile=0.25, fitness_fall="ignore")
    _, plain, _ = evolve._fitness(metrics, q)
    _, until, _ = evolve._fitness(metrics, dataclasses.replace(q, fitness_fall="until_fall"))
    np.testing.assert_allclose(plain, [np.quantile([1.0, 2.0, 3.0, 4.0], 0.25)])
    np.testing.assert_allclose(until, [np.quantile([0.1, 2.0, 0.3, 4.0], 0.25)])


def test_max_abs_u_pl_is_the_largest_magnitude_of_either_sign():
    """A controller whose Purkinje term is -0.7 N m on one hip and +0.1 on the others: the metric is 0.7."""
    pid_only = control.make("pid")
    u_pl = jnp.asarray([-0.7, 0.1, 0.1, 0.1])

    def step(pid_params, state, theta_ref, q_meas, dt, hyper=None):
        state, out = pid_only.step(pid_params, state, theta_ref, q_meas, dt, hyper)
        return state, out._replace(u_pl=u_pl.astype(out.u_fb.dtype))

    met, tr = _one_rollout(rollout.RolloutConfig(duration=0.1, trace_every=1),
                           control.Controller("negative_pl", pid_only.init, step))
    np.testing.assert_allclose(tr.u_pl[-1], u_pl)
    assert float(met.max_abs_u_pl) == pytest.approx(0.7)


def test_an_unresolved_spec_is_refused_before_tracing_with_a_line_naming_for_call():
    # "auto" is resolved once per call, by rollout.for_call; an evaluator built on a spec that skipped it
    # refuses at once (not inside the trace), and for_call gives it the engine the auto rule picks here.
    rc = robot.RobotConfig(backend="auto", control_period=DT)
    spec = rollout.make_spec(rc, rollout.RolloutConfig(duration=DURATION), robot.load_model(rc))
    assert spec.backend == "auto"
    for build in (lambda s: rollout.make_evaluate(s, None), rollout.make_evaluate_flat,
                  lambda s: rollout.one_scan_problem([s, s])):
        with pytest.raises(ValueError, match=r"resolve auto with rollout.for_call"):
            build(spec)
    resolved = rollout.for_call(spec, 4)
    assert resolved.backend == physics.choose("auto", 4) == "native"  # this CPU machine
    assert resolved.engine is resolved.engines["native"]
