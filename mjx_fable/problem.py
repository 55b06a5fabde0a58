"""What an evolution evaluates, built once from a config: the robot, its variants, the genome's
decoding into controller parameters, the search's starting point and the jitted evaluator
(`build_problem`), and how many rollouts one generation of a config steps (`generation_batch`).

`mjx_fable.evolve` runs the loop over a Problem; the study's tests, the renderer and the benchmarks
build theirs from the same config the same way.
"""

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_fable import config as config_lib
from mjx_fable import genome, physics, robot, rollout
from mjx_fable.control import pid

class Problem(NamedTuple):
    """Everything the generation step closes over, built once from a config."""

    cfg: config_lib.ExperimentConfig
    gspec: genome.GenomeSpec
    spec: rollout.RolloutSpec
    model: mjx.Model  # batched over variants
    variants: robot.Variant
    evaluate: Callable
    in_axes: mjx.Model = None  # the model's batch axes (robot.batch_model): 0 on the variant-batched leaves


def rollout_spec(cfg: config_lib.ExperimentConfig, batch: int | None = None, sharded: bool = False,
                 trace: bool = True) -> tuple[mujoco.MjModel, rollout.RolloutSpec]:
    """The one way from a config to what its rollouts run: (the compiled MuJoCo model, the rollout spec
    of its robot, rollout and cerebellum sections), a bad value a ConfigError naming its key. With
    `batch` the engine is chosen once for a call of that many rollouts (`rollout.for_call`); without, the
    spec keeps robot.backend as given (a caller that splits its rollouts into chunks resolves per chunk).
    `trace=False` keeps no trace whatever rollout.trace_every says (an evolution's)."""
    m = robot.load_model(cfg.robot)
    rollout_cfg = cfg.rollout if trace else dataclasses.replace(cfg.rollout, trace_every=0)
    try:
        spec = rollout.make_spec(cfg.robot, rollout_cfg, m, cfg.cerebellum)
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None
    if sharded:
        physics.check_shardable(spec.backend, "evolve.shard")
    return m, (spec if batch is None else rollout.for_call(spec, batch, sharded))


def build_problem(cfg: config_lib.ExperimentConfig) -> Problem:
    """Robot, variants and the jitted evaluator of an evolution (traces are never kept here). The engine
    is chosen once for a generation's batch (a config that names one keeps it); mjx.put_* commit to the
    default device, and a native run on a GPU machine keeps everything on the host."""
    m, spec = rollout_spec(cfg, generation_batch(cfg), cfg.evolve.shard, trace=False)
    mx = physics.to_device(spec.backend, physics.put_model(m))
    variants = evolution_variants(cfg)
    model_b, in_axes = robot.batch_model(mx, spec.index, variants)
    return Problem(
        cfg=cfg,
        gspec=genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid),
        spec=spec,
        model=model_b,
        variants=variants,
        evaluate=rollout.make_evaluate(spec, in_axes),
        in_axes=in_axes,
    )


def evolution_variants(cfg: config_lib.ExperimentConfig) -> robot.Variant:
    """The variants every individual of an evolution is scored on: the robots x frictions grid
    (robot-major), repeated evolve.fitness_draws times (draw-major). The evaluator draws each variant's
    encoder noise from its own key (rollout.make_evaluate), so the copies are independent noise draws,
    and the individual's score is evolve.fitness over all of them (`_fitness`), in the same call."""
    damping, noise = cfg.variants.robots()
    base = robot.grid(damping, noise, cfg.variants.friction)
    r = cfg.evolve.fitness_draws
    return base if r == 1 else jax.tree.map(lambda a: jnp.concatenate([a] * r), base)


def sharded_backend(spec: rollout.RolloutSpec, key: str) -> rollout.RolloutSpec:
    """A sharded run steps its physics in MJX (what jax.sharding splits): auto resolves to it, and an
    engine on the host's cores (robot.backend=native) is refused (physics.check_shardable)."""
    physics.check_shardable(spec.backend, key)
    return rollout.for_call(spec, 0, sharded=True)


def physical_to_params(cfg: config_lib.ExperimentConfig, gspec: genome.GenomeSpec, x: jax.Array) -> rollout.Params:
    """One physical genome (n,) -> rollout params; the PID comes from `cfg.pid` unless evolved."""
    fixed = pid.PIDParams(kp=jnp.asarray(cfg.pid.kp), ki=jnp.asarray(cfg.pid.ki), kd=jnp.asarray(cfg.pid.kd))
    c, p = genome.decode(gspec, x, fixed_pid=fixed, coupling=cfg.rollout.coupling, gamma=cfg.rollout.gamma)
    return rollout.Params(cpg=c, pid=p)


def decode_population(problem: Problem, z: jax.Array) -> rollout.Params:
    """Search vectors (P, n) -> rollout params with leading axis P."""
    return physical_population_to_params(problem, jax.vmap(lambda zi: genome.to_physical(problem.gspec, zi))(z))


def physical_population_to_params(problem: Problem, x: jax.Array) -> rollout.Params:
    """Physical genomes (P, n) -> rollout params with leading axis P."""
    return jax.vmap(lambda xi: physical_to_params(problem.cfg, problem.gspec, xi))(x)


def initial_mean(cfg: config_lib.ExperimentConfig, gspec: genome.GenomeSpec) -> np.ndarray:
    """The search-space start: Table 1's initial CPG values and, when the PID is evolved, `cfg.pid`."""
    x = np.array(gspec.initial, np.float64)
    for name in genome.PID_NAMES:
        if name in gspec.names:
            x[gspec.names.index(name)] = getattr(cfg.pid, name)
    try:
        return np.asarray(genome.to_search(gspec, x), np.float32)
    except ValueError as e:
        raise config_lib.ConfigError(f"pid: the starting gains must lie in Table 2's bounds when evolved: {e}") from None


def generation_batch(cfg: config_lib.ExperimentConfig) -> int:
    """Rollouts one generation of `cfg` evaluates: runs x population x variants (robots x frictions x
    evolve.fitness_draws)."""
    return (cfg.evolve.n_runs * cfg.evolve.population * cfg.variants.n_robots * len(cfg.variants.friction)
            * cfg.evolve.fitness_draws)
