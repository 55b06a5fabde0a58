"""robot.actuator: what reaches a hip. `direct` holds the command; `gazebo_effort` sums Gazebo's effort
jobs (each command applied for robot.effort_duration, truncated to the limit, overlapping jobs added).
Checked on a hand-computed sequence, against a literal simulation of gazebo_ros's job scheduler, and
through the rollout on both physics backends."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_fable import actuator, genome, robot, rollout


def test_direct_holds_the_command_over_the_substeps():
    a = actuator.weights("direct", 0.08, 0.01, 0.002)
    assert a.shape == (5, 1) and np.all(a == 1.0)


def test_the_papers_setting_sums_four_commands_at_every_substep():
    # 20 ms commands of 80 ms each, 2 ms physics: jobs issued 0, 20, 40, 60 ms ago are all active in
    # every substep of the period (elapsed 62..80 ms <= 80 ms); the one of 80 ms ago is not (82 ms).
    a = actuator.weights("gazebo_effort", 0.08, 0.02, 0.002)
    assert a.shape == (10, 4) and np.all(a == 1.0)
    assert actuator.peak_gain(a) == 4.0
    # At a 10 ms command period eight overlap.
    assert actuator.peak_gain(actuator.weights("gazebo_effort", 0.08, 0.01, 0.002)) == 8.0


def test_a_hand_computed_sequence_with_a_duration_off_the_period():
    # duration 50 ms, period 20 ms, step 5 ms (4 substeps): the job issued 40 ms ago is active while
    # 40 + 5 (s + 1) <= 50, i.e. in substeps 0 and 1 only; the one issued 60 ms ago never.
    a = actuator.weights("gazebo_effort", 0.05, 0.02, 0.005)
    np.testing.assert_array_equal(a, [[1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 1, 0]])
    hist = actuator.init(a, 4, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    commands = [1.0, -0.5, 1.56, 0.3]
    want = [[1, 1, 1, 1], [0.5, 0.5, 0.5, 0.5], [2.06, 2.06, 1.06, 1.06], [1.36, 1.36, 1.86, 1.86]]
    for u, w in zip(commands, want):
        hist, applied = actuator.step(a, hist, jnp.full(4, u, hist.dtype))
        np.testing.assert_allclose(np.asarray(applied[:, 0]), w, atol=1e-6)
        np.testing.assert_allclose(np.asarray(applied), np.asarray(applied[:, :1]).repeat(4, 1))  # per hip alike


def _gazebo_scheduler(commands, period_ns, duration_ns, step_ns, limit):
    """A literal transcription of gazebo_ros's forceJointSchedulerSlot + Joint::SetForce, in integer ns:
    each command becomes a job (start = its send time); before every physics step the sim time advances by
    one step and every job with start <= t <= start + duration adds clip(effort, +-limit)."""
    jobs, out, t = [], [], 0
    steps_per_period = period_ns // step_ns
    for k, u in enumerate(commands):
        jobs.append((k * period_ns, u))
        for _ in range(steps_per_period):
            t += step_ns
            out.append(sum(np.clip(e, -limit, limit) for s, e in jobs if s <= t <= s + duration_ns))
            jobs = [(s, e) for s, e in jobs if t <= s + duration_ns]
    return np.array(out)


@pytest.mark.parametrize("period,duration,step", [(0.02, 0.08, 0.002), (0.01, 0.08, 0.002), (0.02, 0.05, 0.005),
                                                  (0.02, 0.01, 0.002)])
def test_the_weights_equal_gazebos_job_scheduler(period, duration, step):
    rng = np.random.default_rng(0)
    commands = np.clip(rng.normal(0.0, 1.5, 30), -robot.MOTOR_LIMIT, robot.MOTOR_LIMIT)  # clipped, as sent
    want = _gazebo_scheduler(commands, round(period * 1e9), round(duration * 1e9), round(step * 1e9), robot.MOTOR_LIMIT)
    a = actuator.weights("gazebo_effort", duration, period, step)
    hist = np.zeros(a.shape[1])
    got = []
    for u in commands:
        hist = np.concatenate([[u], hist[:-1]])
        got.extend(a @ hist)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_bad_actuator_settings_are_named():
    with pytest.raises(ValueError, match="robot.actuator"):
        robot.RobotConfig(actuator="servo")
    with pytest.raises(ValueError, match="robot.effort_duration"):
        robot.RobotConfig(actuator="gazebo_effort", effort_duration=0.001)


def test_mujoco_lets_the_summed_efforts_through():
    m = robot.load_model(robot.RobotConfig(actuator="gazebo_effort", control_period=0.02))
    np.testing.assert_allclose(m.actuator_ctrlrange, [[-4 * robot.MOTOR_LIMIT, 4 * robot.MOTOR_LIMIT]] * 4)
    np.testing.assert_allclose(robot.load_model(robot.RobotConfig(actuator="direct")).actuator_ctrlrange,
                               [[-robot.MOTOR_LIMIT, robot.MOTOR_LIMIT]] * 4)
    assert robot.RobotConfig().actuator == "gazebo_effort"  # the authors' actuator, the default since issue 25


def _traced(backend, actuator_name, duration=0.4):
    rc = robot.RobotConfig(backend=backend, actuator=actuator_name, control_period=0.02)
    rcfg = rollout.RolloutConfig(duration=duration, controller="pid", trace_every=1)
    m = robot.load_model(rc)
    spec = rollout.for_call(rollout.make_spec(rc, rcfg, m), 1)
    gspec = genome.genome_spec(evolve_pid=True)
    x = jnp.asarray(genome.to_physical(gspec, genome.initial_search(gspec)))
    c, p = genome.decode(gspec, x, fixed_pid=genome.FIXED_PID, coupling=rcfg.coupling, gamma=rcfg.gamma)
    v = robot.make_variant()
    metrics, trace = jax.jit(lambda: rollout.rollout(spec, robot.apply_variant(mjx.put_model(m), spec.index, v), v,
                                                     rollout.Params(c, p), jax.random.key(0)))()
    return rc, jax.tree.map(np.asarray, (metrics, trace))


@pytest.mark.parametrize("backend", ["mjx", "native"])
def test_the_rollout_applies_the_summed_commands(backend):
    rc, (metrics, trace) = _traced(backend, "gazebo_effort")
    a = rc.actuator_weights
    hist = np.zeros((a.shape[1], 4))
    want = []
    for u in trace.torque:  # the commands, one per control step (trace_every = 1)
        hist = np.concatenate([u[None], hist[:-1]])
        want.append(np.mean(a @ hist, axis=0))
    np.testing.assert_allclose(trace.applied, want, rtol=1e-5, atol=1e-6)
    assert np.max(np.abs(trace.torque)) <= robot.MOTOR_LIMIT + 1e-6
    # The sum goes past one command's limit at the start's large errors, and the metric sees it.
    assert metrics.max_abs_applied > robot.MOTOR_LIMIT
    np.testing.assert_allclose(metrics.max_abs_applied, np.max(np.abs(want)), rtol=1e-5)


def test_direct_applies_the_command_and_both_backends_agree_under_gazebo():
    _, (_, direct) = _traced("native", "direct")
    np.testing.assert_array_equal(direct.applied, direct.torque)
    # MJX (float32) and native MuJoCo (float64) on the same summed torques: their physics agree to
    # docs/physics.md's float32 parity (a few mm / 0.05 rad over 0.5 s); a wrong substep torque on either
    # side moves a hip by far more (the summed torque is up to 4x one command's).
    _, (_, t_mjx) = _traced("mjx", "gazebo_effort")
    _, (_, t_nat) = _traced("native", "gazebo_effort")
    assert np.max(np.abs(t_mjx.q - t_nat.q)) < 0.05


def test_native_mujoco_replaying_the_summed_efforts_reproduces_the_gazebo_rollout():
    """What the engine steps under gazebo_effort is the summed efforts, not the held command: native
    MuJoCo's mj_step, fed substep by substep with A @ (the last J commands the trace recorded), replays the
    rollout's qpos to float32 rounding (the trace's dtype), while replaying the held commands (direct)
    leaves it by centimetres. (A rollout stepping the held command while the trace's `applied` column still
    showed the sum passed every test before: both engines agreed, because both were wrong.)"""
    rc, (_, trace) = _traced("native", "gazebo_effort", duration=0.4)
    m = robot.load_model(rc)
    a = rc.actuator_weights

    def replay(weights):
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        hist = np.zeros((weights.shape[1], 4))
        qpos = []
        for u in np.asarray(trace.torque, np.float64):  # the commands as the controller sent them (float32)
            hist = np.concatenate([u[None], hist[:-1]])
            for row in weights:
                d.ctrl[:] = row @ hist
                mujoco.mj_step(m, d)
            qpos.append(d.qpos.copy())
        return np.max(np.abs(np.asarray(qpos) - trace.qpos))

    assert replay(a) < 1e-5  # the summed efforts: the rollout itself
    assert replay(np.ones((a.shape[0], 1))) > 1e-2  # the held command: another walk
