"""Per-rollout cerebellum hyper-parameters (rollout.Params.cerebellum): the traced path is the static
one when given the config's values, a vmapped grid over them equals rollouts configured one by one, the
capacity limits the fields, and bad values are named."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_fable import genome, robot, rollout
from mjx_fable.control import cerebellum, lwpr
from mjx_fable.experiments import _enable_x64

DURATION = 0.5  # s, 50 control steps: the fields are created in the first steps
# The traced init_M is jnp.sqrt(init_D) times I where the config's is numpy's Cholesky factor: they can
# differ in the last bit (sqrt(2): 1 ulp), which 50 closed-loop steps with contacts amplify to ~2e-9.
GRID_RTOL = 1e-6


def test_lwpr_update_with_the_config_hyper_equals_the_static_update():
    cfg = lwpr.LWPRConfig(n_in=3, max_rfs=12, init_D=4.0, init_alpha=30.0, w_gen=0.3)
    rng = np.random.default_rng(0)
    X = jnp.asarray(rng.uniform(-1, 1, (150, 3)), jnp.float32)
    Y = jnp.sin(3 * X[:, 0]) * X[:, 1]

    def run(hyper):
        def body(s, xy):
            s, _, _ = lwpr.update(cfg, s, xy[0], xy[1], hyper)
            return s, None
        return jax.lax.scan(body, lwpr.init(cfg), (X, Y))[0]

    static = jax.jit(lambda: run(None))()
    traced = jax.jit(run)(lwpr.config_hyper(cfg))
    assert int(static.n_rfs) > 3
    jax.tree.map(np.testing.assert_array_equal, static, traced)
    # A capacity below max_rfs stops creation there and counts the rest as overflow.
    capped = jax.jit(run)(lwpr.config_hyper(cfg)._replace(capacity=jnp.asarray(2, jnp.int32)))
    assert int(capped.n_rfs) == 2 and int(capped.n_overflow) > 0


def _setup(controller_cfg):
    rc = robot.RobotConfig(backend="native", control_period=0.01)  # deterministic, independent of the batch; 50 steps
    m = robot.load_model(rc)
    spec = rollout.for_call(rollout.make_spec(rc, rollout.RolloutConfig(duration=DURATION, controller="pid+cerebellum"), m,
                             controller_cfg), 1)
    gspec = genome.genome_spec(evolve_pid=True)
    z0 = jnp.asarray(genome.initial_search(gspec), jnp.float64)
    c, p = genome.decode(gspec, genome.to_physical(gspec, z0), fixed_pid=genome.FIXED_PID, coupling=5.0, gamma=4.0)
    return spec, rollout.Params(cpg=c, pid=p)


GRID = dict(beta=[0.0, 0.07, 0.3], w_gen=[0.6, 0.5, 0.6], init_D=[0.7, 8.0, 20.0], init_alpha=[500.0, 500.0, 50.0],
            capacity=[16, 16, 3])


def test_a_vmapped_hyper_grid_equals_rollouts_configured_one_by_one():
    base = cerebellum.CerebellumConfig(max_rfs=16)
    v = robot.make_variant(0.15, 0.05, 1.0)
    key = jax.random.key(2)
    with _enable_x64(True):
        spec, params = _setup(base)
        hyp = cerebellum.hyper(cerebellum.make_spec(base, robot.MOTOR_LIMIT), dtype=jnp.float64, **GRID)
        n = len(GRID["beta"])
        batch = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), params)._replace(cerebellum=hyp)
        grid, _ = jax.block_until_ready(jax.jit(jax.vmap(lambda p: rollout.rollout(spec, None, v, p, key)))(batch))
        for i in range(n):
            one_cfg = dataclasses.replace(base, beta=GRID["beta"][i], w_gen=GRID["w_gen"][i], init_D=GRID["init_D"][i],
                                          init_alpha=GRID["init_alpha"][i], max_rfs=GRID["capacity"][i])
            spec_i, _ = _setup(one_cfg)  # a capacity below 16 is the same as that many slots
            met, _ = jax.block_until_ready(jax.jit(lambda: rollout.rollout(spec_i, None, v, params, key))())
            for name in ("distance", "rmse", "n_rfs_max", "n_overflow", "share"):
                np.testing.assert_allclose(getattr(grid, name)[i], getattr(met, name), rtol=GRID_RTOL, atol=1e-12,
                                           err_msg=f"{name} of grid point {i}")
    # The grid points differ, and the capacity of 3 holds.
    assert len({round(float(x), 9) for x in grid.rmse}) == n
    assert int(np.max(grid.n_rfs_max[2])) <= 3 and int(np.sum(grid.n_overflow[2])) > 0
    assert int(np.max(grid.n_rfs_max[1])) > 3


def test_bad_hyper_values_are_named():
    spec = cerebellum.make_spec(cerebellum.CerebellumConfig(max_rfs=8), robot.MOTOR_LIMIT)
    for kw, name in ((dict(beta=-1.0), "beta"), (dict(w_gen=[0.5, 1.5]), "w_gen"), (dict(init_D=0.0), "init_D"),
                     (dict(init_alpha=-2.0), "init_alpha"), (dict(capacity=9), "capacity"), (dict(capacity=2.5), "capacity")):
        with pytest.raises(ValueError, match=f"cerebellum.{name}"):
            cerebellum.hyper(spec, **kw)
    h = cerebellum.hyper(spec, beta=[0.0, 0.1], w_gen=0.5)
    assert h.beta.shape == (2,) and h.lwpr.init_D.shape == (2, 5, 5) and h.lwpr.capacity.dtype == jnp.int32
