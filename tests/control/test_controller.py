"""The controllers behind control.Controller, checked on a rollout's trace of every control step: the
command each one sends is Eq. 10 (pid: clip(u_fb); pid+cerebellum: clip(u_fb + u_lwpr + u_pl)), recomputed
here in NumPy from the trace's own u_fb, u_lwpr and u_pl."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from mjx_fable import genome, robot, rollout
from mjx_fable.control import cerebellum

DURATION = 0.5  # s: 50 control steps, enough for the ULMs to grow fields and the Purkinje weights to act
RAMP = 0.2  # s: cerebellum.output_ramp, over the first 20 of the 50 steps
K = 8  # receptive fields per leg: small (the cost), and nothing here depends on it
# float32 sums of three terms of size <= a few N m: rounding well below this.
ATOL = 1e-5


@pytest.fixture(scope="module", params=["pid", "pid+cerebellum"])
def traced(request):
    """Table 1's initial gait on the nominal robot, native physics (cheap to compile), a trace of every step."""
    rc = robot.RobotConfig(backend="native")
    rcfg = rollout.RolloutConfig(duration=DURATION, trace_every=1, controller=request.param)
    m = robot.load_model(rc)
    # A fade-in that ends inside the run (the default 5 s would keep u_im below a tenth here): the trace's
    # u_lwpr and u_pl are what entered the command, so Eq. 10 holds through the ramp and after it.
    cb = cerebellum.CerebellumConfig(max_rfs=K, output_ramp=RAMP)
    spec = rollout.for_call(rollout.make_spec(rc, rcfg, m, cb), 1)
    g14 = genome.genome_spec(evolve_pid=False)
    c, p = genome.decode(g14, genome.to_physical(g14, jnp.asarray(genome.initial_search(g14))),
                         fixed_pid=genome.FIXED_PID, coupling=rcfg.coupling, gamma=rcfg.gamma)
    v = robot.make_variant(0.15, 0.05, ((0.0, 1.0),))
    mv = robot.apply_variant(mjx.put_model(m), spec.index, v)
    met, tr = jax.jit(lambda k: rollout.rollout(spec, mv, v, rollout.Params(c, p), k))(jax.random.key(0))
    return request.param, jax.device_get(met), jax.device_get(tr)


def _command(tr) -> np.ndarray:
    """The command the controller sent at each step, as the trace records it: its `command` field where the
    rollout keeps one beside the torque applied, else `torque` (which then is the command)."""
    return np.asarray(getattr(tr, "command", tr.torque), np.float64)


def test_the_command_is_eq_10_at_every_step(traced):
    name, met, tr = traced
    assert not bool(met.invalid)
    u_fb, u_lwpr, u_pl = (np.asarray(u, np.float64) for u in (tr.u_fb, tr.u_lwpr, tr.u_pl))
    expected = np.clip(u_fb + u_lwpr + u_pl, -robot.MOTOR_LIMIT, robot.MOTOR_LIMIT)
    np.testing.assert_allclose(_command(tr), expected, rtol=0, atol=ATOL)
    if name == "pid":
        assert not np.any(u_lwpr) and not np.any(u_pl)
        return
    # Not vacuous: both cerebellar terms act, and leaving either out changes the command somewhere.
    # (u_pl is small this early: the Purkinje layer reads only trustworthy fields, > 10 samples each.)
    assert np.max(np.abs(u_lwpr)) > 0.05 and np.max(np.abs(u_pl)) > 0.01
    for dropped in (u_lwpr, u_pl):
        without = np.clip(u_fb + u_lwpr + u_pl - dropped, -robot.MOTOR_LIMIT, robot.MOTOR_LIMIT)
        assert np.max(np.abs(without - expected)) > 100 * ATOL
