"""The evolution loop: evosax ask -> decode -> one jitted evaluation -> tell, S runs in lockstep.

The unit is a batch of `n_runs` independent strategy states (DESIGN.md, "the sweep axis"): one vmapped
ask, one evaluation call over all S x population x variants rollouts, one vmapped tell, all inside one
`jit` per generation. S = 1 is the paper.

Sign convention, in one place: evosax minimises, so `fitness = -mean distance` (`_fitness`). A rollout
that produced a non-finite or exploded state gets `INVALID_FITNESS`, worse than any distance, and is
counted in the log; it is never dropped.

Outputs (in the run folder): `config.yaml` (resolved config), `generations.jsonl` (one line per
generation), `best_genome.json` (readable physical parameters), `checkpoint.npz` (strategy states,
key and generation count, replaced atomically after every generation; `resume=True` continues from it).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from evosax import algorithms as evosax_algorithms
from mujoco import mjx

from mjx_fable import config as config_lib
from mjx_fable import genome, pid, robot, rollout

STRATEGIES = config_lib.STRATEGIES  # evosax class names usable in `evolve.strategy`
INVALID_FITNESS = 1e6  # m of "negative distance"; worse than any walk


class Problem(NamedTuple):
    """Everything the generation step closes over, built once from a config."""

    cfg: config_lib.ExperimentConfig
    gspec: genome.GenomeSpec
    spec: rollout.RolloutSpec
    model: mjx.Model  # batched over variants
    variants: robot.Variant
    evaluate: Callable


def build_problem(cfg: config_lib.ExperimentConfig) -> Problem:
    """Robot, variants and the jitted evaluator of an evolution (traces are never kept here)."""
    m = robot.load_model(cfg.robot)
    try:
        spec = rollout.make_spec(cfg.robot, dataclasses.replace(cfg.rollout, trace_every=0), m, cfg.cerebellum)
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None
    mx = mjx.put_model(m)
    v = cfg.variants
    variants = robot.grid(v.hip_damping, v.noise_level, v.friction)
    model_b, in_axes = robot.batch_model(mx, spec.index, variants)
    return Problem(
        cfg=cfg,
        gspec=genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid),
        spec=spec,
        model=model_b,
        variants=variants,
        evaluate=rollout.make_evaluate(spec, in_axes),
    )


def physical_to_params(cfg: config_lib.ExperimentConfig, gspec: genome.GenomeSpec, x: jax.Array) -> rollout.Params:
    """One physical genome (n,) -> rollout params; the PID comes from `cfg.pid` unless evolved."""
    fixed = pid.PIDParams(kp=jnp.asarray(cfg.pid.kp), ki=jnp.asarray(cfg.pid.ki), kd=jnp.asarray(cfg.pid.kd))
    c, p = genome.decode(gspec, x, fixed_pid=fixed, coupling=cfg.rollout.coupling, gamma=cfg.rollout.gamma)
    return rollout.Params(cpg=c, pid=p)


def decode_population(problem: Problem, z: jax.Array) -> rollout.Params:
    """Search vectors (P, n) -> rollout params with leading axis P."""
    return jax.vmap(lambda zi: physical_to_params(problem.cfg, problem.gspec, genome.to_physical(problem.gspec, zi)))(z)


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


def _fitness(metrics: rollout.Metrics) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(fitness to minimise, mean distance, invalid flag) per individual from (P, V) metrics."""
    distance = jnp.mean(metrics.distance, axis=-1)
    invalid = jnp.any(metrics.invalid, axis=-1) | ~jnp.isfinite(distance)
    fitness = jnp.where(invalid, INVALID_FITNESS, -distance)
    return fitness, jnp.where(invalid, 0.0, distance), invalid


def make_strategy(cfg: config_lib.EvolveConfig, n_dims: int):
    cls = getattr(evosax_algorithms, STRATEGIES[cfg.strategy])
    return cls(population_size=cfg.population, solution=jnp.zeros(n_dims))


class EvoState(NamedTuple):
    strategy: object  # evosax state, leading axis S
    key: jax.Array
    best_fitness: jax.Array  # (S,)
    best_z: jax.Array  # (S, n)
    best_distance: jax.Array  # (S,)
    best_rmse: jax.Array  # (S,)


class GenLog(NamedTuple):
    distance: jax.Array  # (S, P) mean distance per individual
    rmse: jax.Array  # (S, P)
    invalid: jax.Array  # (S, P)
    fallen: jax.Array  # (S, P) any variant fallen
    std: jax.Array  # (S,) strategy step size (mean over dims if vector)


def init_state(problem: Problem, strategy, key: jax.Array) -> EvoState:
    cfg = problem.cfg.evolve
    n = problem.gspec.size
    params = strategy.default_params.replace(std_init=cfg.sigma_init)
    mean = jnp.asarray(initial_mean(problem.cfg, problem.gspec))
    k_init, key = jax.random.split(key)
    init_keys = jax.random.split(k_init, cfg.n_runs)
    states = jax.vmap(lambda k: strategy.init(k, mean, params))(init_keys)
    s = cfg.n_runs
    state = EvoState(
        strategy=states,
        key=key,
        best_fitness=jnp.full((s,), jnp.inf),
        best_z=jnp.tile(mean, (s, 1)),
        best_distance=jnp.zeros((s,)),
        best_rmse=jnp.full((s,), jnp.nan),
    )
    # Strong dtypes: a weakly typed leaf here would come back strong from the generation step and
    # make the second generation recompile.
    return jax.tree.map(lambda x: x if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else jnp.asarray(x, dtype=x.dtype), state)


def make_generation(problem: Problem, strategy):
    """One generation of all S runs, jitted once: (EvoState) -> (EvoState, GenLog)."""
    cfg = problem.cfg.evolve
    s, p = cfg.n_runs, cfg.population
    params = strategy.default_params.replace(std_init=cfg.sigma_init)

    def generation(state: EvoState):
        key, k_ask, k_eval, k_tell = jax.random.split(state.key, 4)
        z, strat = jax.vmap(lambda k, st: strategy.ask(k, st, params))(jax.random.split(k_ask, s), state.strategy)
        params_sp = jax.vmap(lambda zz: decode_population(problem, zz))(z)  # leading (S, P)
        # One evaluation key per run: individuals of a run share noise draws (common random numbers),
        # independent runs do not.
        metrics, _ = jax.vmap(problem.evaluate, in_axes=(None, None, 0, 0))(
            problem.model, problem.variants, params_sp, jax.random.split(k_eval, s)
        )
        fitness, distance, invalid = _fitness(metrics)
        rmse = jnp.mean(metrics.rmse, axis=-1)
        fallen = jnp.any(metrics.fallen, axis=-1)
        strat, _ = jax.vmap(lambda k, zz, f, st: strategy.tell(k, zz, f, st, params))(
            jax.random.split(k_tell, s), z, fitness, strat
        )
        i = jnp.argmin(fitness, axis=1)
        gen_best = fitness[jnp.arange(s), i]
        better = gen_best < state.best_fitness
        new = EvoState(
            strategy=strat,
            key=key,
            best_fitness=jnp.where(better, gen_best, state.best_fitness),
            best_z=jnp.where(better[:, None], z[jnp.arange(s), i], state.best_z),
            best_distance=jnp.where(better, distance[jnp.arange(s), i], state.best_distance),
            best_rmse=jnp.where(better, rmse[jnp.arange(s), i], state.best_rmse),
        )
        std = jnp.mean(jnp.reshape(strat.std, (s, -1)), axis=1)
        return new, GenLog(distance=distance, rmse=rmse, invalid=invalid, fallen=fallen, std=std)

    return jax.jit(generation)


# ---------------------------------------------------------------------------------------------
# Checkpoints: plain npz (arrays by tree path) + json counters; no pickle.


def _flatten(tree) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def _unflatten(template, arrays: dict[str, np.ndarray], source: Path):
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for path, leaf in leaves:
        name = jax.tree_util.keystr(path)
        if name not in arrays:
            raise config_lib.ConfigError(f"checkpoint {source}: missing array {name}; was it written by another config?")
        arr = arrays[name]
        if arr.shape != np.shape(leaf):
            raise config_lib.ConfigError(f"checkpoint {source}: {name} has shape {arr.shape}, expected {np.shape(leaf)}")
        out.append(jnp.asarray(arr, dtype=jnp.asarray(leaf).dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


def _atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


_GENERATION = "generations_done"


def save_checkpoint(out: Path, state: EvoState, generation: int) -> None:
    """One atomic file: the state's arrays by tree path and the number of generations done."""
    arrays = _flatten(state._replace(key=jax.random.key_data(state.key)))
    arrays[_GENERATION] = np.asarray(generation)

    def write(path):
        with open(path, "wb") as f:
            np.savez(f, **arrays)

    _atomic_write(out / "checkpoint.npz", write)


def load_checkpoint(out: Path, template: EvoState) -> tuple[EvoState, int]:
    npz = out / "checkpoint.npz"
    if not npz.is_file():
        raise FileNotFoundError(f"--resume: no checkpoint in {out} (expected checkpoint.npz)")
    with np.load(npz) as f:
        arrays = dict(f)
    if _GENERATION not in arrays:
        raise config_lib.ConfigError(f"checkpoint {npz}: no {_GENERATION} entry; not written by mjx-fable evolve")
    tmpl = template._replace(key=jax.random.key_data(template.key))
    state = _unflatten(tmpl, arrays, npz)
    state = state._replace(key=jax.random.wrap_key_data(state.key))
    return state, int(arrays[_GENERATION])


# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Result:
    out: Path
    generations: int
    best_distance: np.ndarray  # (S,)
    best_genome: list[dict[str, float]]  # per run
    wall_s: float


def _num(x) -> float | None:
    """A JSON number, or null for NaN/inf (strict JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _best_genome_doc(problem: Problem, state: EvoState, generation: int) -> dict:
    runs = []
    for r in range(problem.cfg.evolve.n_runs):
        x = np.asarray(genome.to_physical(problem.gspec, state.best_z[r]), np.float64)
        runs.append(
            {
                "run": r,
                "distance_m": _num(state.best_distance[r]),
                "rmse_rad": _num(state.best_rmse[r]),
                "params": genome.as_dict(problem.gspec, x),
            }
        )
    return {
        "experiment": problem.cfg.name,
        "generation": generation,
        "evolve_pid": problem.cfg.evolve.evolve_pid,
        "pid": config_lib.to_dict(problem.cfg.pid) if not problem.cfg.evolve.evolve_pid else "evolved",
        "runs": runs,
    }


def run(
    cfg: config_lib.ExperimentConfig,
    out: str | Path,
    resume: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
) -> Result:
    """Run (or resume) an evolution into folder `out`."""
    out = Path(out)
    config_path = out / "config.yaml"
    if resume:
        if not config_path.is_file():
            raise FileNotFoundError(f"--resume: {config_path} not found; nothing to resume in {out}")
        saved = config_lib.load(config_path)
        if saved != cfg:
            raise config_lib.ConfigError(
                f"--resume: the config differs from the one saved in {config_path}; "
                "resume with the same config (or without --config/overrides, which loads the saved one)"
            )
    elif (out / "checkpoint.npz").exists():
        raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")

    t0 = time.perf_counter()
    problem = build_problem(cfg)  # every config problem surfaces here, before anything is written
    strategy = make_strategy(cfg.evolve, problem.gspec.size)
    state = init_state(problem, strategy, jax.random.key(cfg.evolve.seed))
    start = 0
    log_path = out / "generations.jsonl"
    if not resume:
        out.mkdir(parents=True, exist_ok=True)
        config_path.write_text(config_lib.dump(cfg))
        log_path.write_text("")  # a fresh run owns its log (drops lines of a run that died before a checkpoint)
    else:
        state, start = load_checkpoint(out, state)
        # Drop log lines written after the checkpoint (a crash between log and checkpoint).
        if log_path.exists():
            lines = [ln for ln in log_path.read_text().splitlines() if ln.strip()]
            kept = [ln for ln in lines if json.loads(ln)["generation"] < start]
            log_path.write_text("".join(ln + "\n" for ln in kept))
    generation = make_generation(problem, strategy)

    for g in range(start, cfg.evolve.generations):
        tg = time.perf_counter()
        state, log = generation(state)
        log = jax.device_get(log)
        wall = time.perf_counter() - tg
        row = {
            "generation": g,
            "best_distance": float(np.max(log.distance)),
            "mean_distance": float(np.mean(log.distance)),
            "best_so_far": float(np.max(np.asarray(state.best_distance))),
            "best_rmse": _num(np.asarray(log.rmse).reshape(-1)[np.argmax(log.distance)]),
            "std": float(np.mean(log.std)),
            "invalid": int(np.sum(log.invalid)),
            "fallen": int(np.sum(log.fallen)),
            "wall_s": round(wall, 3),
        }
        if cfg.evolve.n_runs > 1:
            row["best_distance_per_run"] = np.max(log.distance, axis=1).round(5).tolist()
        with open(log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        _atomic_write(
            out / "best_genome.json",
            lambda p: p.write_text(json.dumps(_best_genome_doc(problem, state, g), indent=2)),
        )
        save_checkpoint(out, state, g + 1)
        if progress is not None:
            progress(g + 1, cfg.evolve.generations, row)

    return Result(
        out=out,
        generations=cfg.evolve.generations,
        best_distance=np.asarray(state.best_distance),
        best_genome=_best_genome_doc(problem, state, cfg.evolve.generations - 1)["runs"],
        wall_s=time.perf_counter() - t0,
    )
