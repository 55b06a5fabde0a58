"""Where a new controller goes (docs/architecture.md, "Where a new ... goes"): its step in a module of
`control/` and one entry in `control.CONTROLLERS`, nothing else. A toy controller (the PID's feedback
halved, here in the test instead of its module) is registered that way alone, and the whole stack runs
it: a config names it, a problem evaluates it, an evolution logs it, with nothing else changed."""

import jax
import jax.numpy as jnp
import numpy as np

from mjx_fable import config, control, evolve, genome, runfolder
from mjx_fable import problem as problem_lib
from mjx_fable.control import pid
from mjx_fable.robot import MOTOR_LIMIT, N_LEGS

SMALL = ["robot.collision=feet", "robot.backend=native", "rollout.duration=0.4", "variants.friction=[1.0]",
         "evolve.population=2", "evolve.generations=1"]


def _half_pid(cfg) -> control.Controller:
    """What a module `control/half.py` would hold: the PID's output halved."""
    def init(dtype):
        return pid.init(N_LEGS, dtype)

    def step(pid_params, state, theta_ref, q_meas, dt, hyper=None):
        state, u_fb = pid.step(pid_params, state, theta_ref - q_meas, dt)
        zeros, none = jnp.zeros_like(u_fb), jnp.zeros(u_fb.shape, jnp.int32)
        return state, control.ControlOutput(jnp.clip(0.5 * u_fb, -MOTOR_LIMIT, MOTOR_LIMIT), u_fb, zeros, zeros,
                                            none, none)

    return control.Controller("half", init, step)


def _rmse(controller: str) -> float:
    cfg = config.load(None, [*SMALL, f"rollout.controller={controller}"])
    p = problem_lib.build_problem(cfg)
    x = genome.to_physical(p.gspec, problem_lib.initial_mean(cfg, p.gspec))
    params = problem_lib.physical_population_to_params(p, jnp.asarray(x)[None])
    metrics, _ = p.evaluate(p.model, p.variants, params, jax.random.key(0))
    return float(np.asarray(metrics.rmse)[0, 0])


def test_a_new_controller_is_a_step_and_one_registry_entry(monkeypatch, tmp_path):
    monkeypatch.setitem(control.CONTROLLERS, "half", _half_pid)  # the one line a new module adds
    half, full = _rmse("half"), _rmse("pid")
    assert np.isfinite(half) and half > full  # half the feedback tracks worse, on the same gait and robot
    cfg = config.load(None, [*SMALL, "rollout.controller=half"])
    result = evolve.run(cfg, tmp_path / "run")
    assert result.physics == ["native"] and np.isfinite(result.best_distance).all()
    rows = runfolder.load_individuals(tmp_path / "run")
    assert rows["x"].shape[:3] == (1, 1, 2)  # one generation, one run, two individuals, as scored
