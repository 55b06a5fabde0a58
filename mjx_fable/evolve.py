"""The evolution loop: evosax ask -> decode -> one jitted evaluation -> tell, S runs in lockstep.

The unit is a batch of `n_runs` independent strategy states (DESIGN.md, "the sweep axis"): one vmapped
ask, one evaluation call over all S x population x variants rollouts, one vmapped tell, all inside one
`jit` per generation. S = 1 is the paper.

Sign convention, in one place: evosax minimises, so `fitness = -mean distance` (`_fitness`). A rollout
that produced a non-finite or exploded state gets `INVALID_FITNESS`, worse than any distance, and is
counted in the log; it is never dropped. A run whose whole generation is invalid is not told (its
strategy state stays as it was, and the log counts it): with every fitness tied, CMA-ES would give all
samples the same positive weight and move its mean toward the invalid samples.

The best genome is saved exactly as it was scored: the generation returns the physical vectors it
decoded inside the jitted call, and those float32 values are written (an eager re-decode can differ by
an ulp, which this chaotic system amplifies into a different walk).

Outputs (in the run folder): `config.yaml` (resolved config), `generations.jsonl` (one line per
generation), `best_genome.json` (readable physical parameters), `checkpoint.npz` (strategy states,
key and generation count, replaced atomically after every generation; `resume=True` continues from it),
and, once the run ends, `fitness.png` + `fitness.csv` (each run's best and mean per generation).
"""


import dataclasses
import hashlib
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from evosax import algorithms as evosax_algorithms
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import mjx

from mjx_fable import config as config_lib
from mjx_fable import files, genome, memory, physics, plots, robot, rollout
from mjx_fable.control import pid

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
    in_axes: mjx.Model = None  # the model's batch axes (robot.batch_model): 0 on the variant-batched leaves


def build_problem(cfg: config_lib.ExperimentConfig) -> Problem:
    """Robot, variants and the jitted evaluator of an evolution (traces are never kept here)."""
    m = robot.load_model(cfg.robot)
    try:
        spec = rollout.make_spec(cfg.robot, dataclasses.replace(cfg.rollout, trace_every=0), m, cfg.cerebellum)
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None
    if cfg.evolve.shard:
        spec = _sharded_backend(spec, "evolve.shard")
    # mjx.put_* commit to the default device; a native run on a GPU machine keeps everything on the host.
    spec = dataclasses.replace(spec, data0=physics.to_device(spec.backend, spec.data0))
    mx = physics.to_device(spec.backend, mjx.put_model(m))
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


def _sharded_backend(spec: rollout.RolloutSpec, key: str) -> rollout.RolloutSpec:
    """A sharded run steps its physics in MJX (what jax.sharding splits): auto resolves to it, and an
    engine on the host's cores (robot.backend=native) is refused (physics.check_shardable)."""
    physics.check_shardable(spec.backend, key)
    return spec.with_backend(0, sharded=True)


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


def _fitness(metrics: rollout.Metrics, cfg: config_lib.EvolveConfig = config_lib.EvolveConfig()
             ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(fitness to minimise, score, invalid flag) per individual from (P, V) metrics; the score is the
    mean distance over the variants, or their `cfg.fitness_quantile`-quantile (evolve.fitness); with
    evolve.fitness_fall = until_fall a rollout that flipped counts the distance it had walked when it did."""
    per_variant = metrics.distance_until_fall if cfg.fitness_fall == "until_fall" else metrics.distance
    if cfg.fitness == "quantile":
        distance = jnp.quantile(per_variant, cfg.fitness_quantile, axis=-1)
    else:
        distance = jnp.mean(per_variant, axis=-1)
    invalid = jnp.any(metrics.invalid, axis=-1) | ~jnp.isfinite(distance)
    fitness = jnp.where(invalid, INVALID_FITNESS, -distance)
    return fitness, jnp.where(invalid, 0.0, distance), invalid


def make_strategy(cfg: config_lib.EvolveConfig, n_dims: int):
    name = STRATEGIES[cfg.strategy]
    cls = getattr(evosax_algorithms, name)
    kwargs = {}
    if name == "Open_ES":
        kwargs["optimizer"] = optax.adam(cfg.learning_rate)
        kwargs["std_schedule"] = optax.constant_schedule(cfg.sigma_init)  # (evosax ignores std_init here)
    elif name == "RandomSearch":
        # Uniform over the normalised box [0, 1]^n, i.e. over every parameter's bounds.
        kwargs["sampling_fn"] = lambda key: jax.random.uniform(key, (n_dims,))
    return cls(population_size=cfg.population, solution=jnp.zeros(n_dims), **kwargs)


def strategy_params(strategy, cfg: config_lib.EvolveConfig):
    """The strategy's default parameters with the initial step size sigma_init (where it has one)."""
    params = strategy.default_params
    return params.replace(std_init=cfg.sigma_init) if hasattr(params, "std_init") else params


class EvoState(NamedTuple):
    strategy: object  # evosax state, leading axis S
    key: jax.Array
    best_fitness: jax.Array  # (S,)
    best_z: jax.Array  # (S, n) search vector of the best so far
    best_x: jax.Array  # (S, n) its physical genome, exactly as decoded and scored in the generation
    best_distance: jax.Array  # (S,)
    best_rmse: jax.Array  # (S,)
    best_rmse_window: jax.Array  # (S,) its RMSE over the after-learning window (rollout.rmse_window_start on)


class GenLog(NamedTuple):
    distance: jax.Array  # (S, P) mean distance per individual
    rmse: jax.Array  # (S, P)
    rmse_window: jax.Array  # (S, P) RMSE after learning (mean over variants)
    n_rfs_max: jax.Array  # (S, P) int32, most receptive fields any leg reached on any variant (0 under pid)
    overflow: jax.Array  # (S, P) int32, updates that wanted a new field while all K slots were full (legs, variants)
    invalid: jax.Array  # (S, P)
    fallen: jax.Array  # (S, P) any variant fallen
    std: jax.Array  # (S,) strategy step size (mean over dims if vector)
    told: jax.Array  # (S,) bool: the strategy was told (False: no valid rollout, state kept)
    x: jax.Array  # (S, P, n) the physical genomes evaluated, as scored


def init_state(problem: Problem, strategy, key: jax.Array) -> EvoState:
    cfg = problem.cfg.evolve
    n = problem.gspec.size
    params = strategy_params(strategy, cfg)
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
        best_x=jnp.tile(genome.to_physical(problem.gspec, mean), (s, 1)),
        best_distance=jnp.zeros((s,)),
        best_rmse=jnp.full((s,), jnp.nan),
        best_rmse_window=jnp.full((s,), jnp.nan),
    )
    # Strong dtypes: a weakly typed leaf here would come back strong from the generation step and
    # make the second generation recompile.
    return jax.tree.map(lambda x: x if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else jnp.asarray(x, dtype=x.dtype), state)


class _Asked(NamedTuple):
    """A generation between ask and tell: what was asked, and the evaluation's inputs."""

    key: jax.Array  # the state's key for the next generation
    k_tell: jax.Array
    z: jax.Array  # (S, P, n) search vectors
    strategy: object  # the strategy states after ask, leading axis S
    x: jax.Array  # (S, P, n) the physical genomes, as scored
    params: rollout.Params  # leading (S, P)
    keys: jax.Array  # (S,) one evaluation key per run


def _ask_tell(problem: Problem, strategy):
    """A generation's two halves around its evaluation, not jitted: `ask(state) -> _Asked` and
    `tell(state, asked, metrics) -> (EvoState, GenLog)`, metrics leading (S, P, V)."""
    cfg = problem.cfg.evolve
    s, p = cfg.n_runs, cfg.population
    params = strategy_params(strategy, cfg)
    population_sharding = replicated = None
    if cfg.shard:
        n_dev = jax.device_count()
        if p % n_dev:
            raise config_lib.ConfigError(
                f"evolve.population: with evolve.shard it must be a multiple of the {n_dev} devices, got {p}")
        mesh = Mesh(np.asarray(jax.devices()), ("batch",))
        population_sharding = NamedSharding(mesh, PartitionSpec(None, "batch"))
        replicated = NamedSharding(mesh, PartitionSpec())

    def ask(state: EvoState) -> _Asked:
        key, k_ask, k_eval, k_tell = jax.random.split(state.key, 4)
        z, strat = jax.vmap(lambda k, st: strategy.ask(k, st, params))(jax.random.split(k_ask, s), state.strategy)
        x = jax.vmap(jax.vmap(lambda zi: genome.to_physical(problem.gspec, zi)))(z)  # (S, P, n), as scored
        params_sp = jax.vmap(lambda xx: physical_population_to_params(problem, xx))(x)  # leading (S, P)
        if cfg.shard:
            # Only the evaluation is split over the devices (population axis); what the strategy sees
            # (z, the metrics) is pinned replicated, so ask and tell compute exactly as on one device.
            z, x = jax.lax.with_sharding_constraint((z, x), replicated)
            params_sp = jax.lax.with_sharding_constraint(params_sp, population_sharding)
        # One evaluation key per run: individuals of a run share noise draws (common random numbers),
        # independent runs do not.
        return _Asked(key, k_tell, z, strat, x, params_sp, jax.random.split(k_eval, s))

    def tell(state: EvoState, asked: _Asked, metrics: rollout.Metrics) -> tuple[EvoState, GenLog]:
        z, x, strat = asked.z, asked.x, asked.strategy
        if cfg.shard:
            metrics = jax.lax.with_sharding_constraint(metrics, replicated)
        fitness, distance, invalid = _fitness(metrics, cfg)
        rmse = jnp.mean(metrics.rmse, axis=-1)
        rmse_window = jnp.mean(metrics.rmse_window, axis=-1)
        fallen = jnp.any(metrics.fallen, axis=-1)
        told, _ = jax.vmap(lambda k, zz, f, st: strategy.tell(k, zz, f, st, params))(
            jax.random.split(asked.k_tell, s), z, fitness, strat
        )
        # A run with no valid rollout keeps its state (see the module docstring).
        any_valid = jnp.any(~invalid, axis=1)  # (S,)
        strat = jax.tree.map(
            lambda t, old: jnp.where(jnp.reshape(any_valid, (s,) + (1,) * (t.ndim - 1)), t, old), told, state.strategy
        )
        i = jnp.argmin(fitness, axis=1)
        gen_best = fitness[jnp.arange(s), i]
        better = (gen_best < state.best_fitness) & any_valid
        new = EvoState(
            strategy=strat,
            key=asked.key,
            best_fitness=jnp.where(better, gen_best, state.best_fitness),
            best_z=jnp.where(better[:, None], z[jnp.arange(s), i], state.best_z),
            best_x=jnp.where(better[:, None], x[jnp.arange(s), i], state.best_x),
            best_distance=jnp.where(better, distance[jnp.arange(s), i], state.best_distance),
            best_rmse=jnp.where(better, rmse[jnp.arange(s), i], state.best_rmse),
            best_rmse_window=jnp.where(better, rmse_window[jnp.arange(s), i], state.best_rmse_window),
        )
        # Step size (mean over dimensions); a strategy without one (random search) logs NaN (null).
        std = jnp.mean(jnp.reshape(strat.std, (s, -1)), axis=1) if hasattr(strat, "std") else jnp.full((s,), jnp.nan)
        return new, GenLog(
            distance=distance, rmse=rmse, rmse_window=rmse_window,
            n_rfs_max=jnp.max(metrics.n_rfs_max, axis=(-2, -1)), overflow=jnp.sum(metrics.n_overflow, axis=(-2, -1)),
            invalid=invalid, fallen=fallen, std=std, told=any_valid, x=x,
        )

    return ask, tell


def generation_fn(problem: Problem, strategy):
    """One generation of all S runs, not jitted: (EvoState) -> (EvoState, GenLog).

    `make_generation` jits it alone; a sweep (`run_sweep`) jits the generations of all its arms together
    (`sweep_generation_fn`).
    """
    ask, tell = _ask_tell(problem, strategy)

    def generation(state: EvoState):
        asked = ask(state)
        metrics, _ = jax.vmap(problem.evaluate, in_axes=(None, None, 0, 0))(
            problem.model, problem.variants, asked.params, asked.keys
        )
        return tell(state, asked, metrics)

    return generation


def one_scan_problem(problems: dict[str, Problem]) -> str | None:
    """Why a sweep's arms cannot evaluate in one scan (`sweep_generation_fn`), or None where they can:
    rollout.one_scan_problem of their specs (one model, one engine on the JAX device, one length), and
    no arm sharded (each splits its own population over the devices)."""
    if len(problems) < 2:
        return "one arm"
    sharded = [name for name, p in problems.items() if p.cfg.evolve.shard]
    if sharded:
        return f"arms.{sharded[0]}.evolve.shard splits its own population over the devices"
    return rollout.one_scan_problem([p.spec.with_backend(generation_batch(p.cfg)) for p in problems.values()])


def sweep_generation_fn(problems: dict[str, Problem], strategies: dict, one_scan: bool = True):
    """One generation of every arm, not jitted: ({arm: EvoState}) -> {arm: (EvoState, GenLog)}.

    With `one_scan` (and `one_scan_problem` None) every arm asks, then one evaluation steps all arms'
    rollouts in a single scan (rollout.make_evaluate_arms: each arm's controller over its own robots,
    one physics step over all of them), then every arm is told: the same asks, rollouts and noise keys
    as each arm's `generation_fn`, the metrics equal up to the rounding of another batch layout
    (docs/decisions.md, "Sweeps on MJX: every arm in one scan"), and one scan's launches per control
    step instead of one per arm. Otherwise each arm's generation runs as it would alone, their scans
    one after the other inside the same program.
    """
    names = list(problems)
    if not one_scan or one_scan_problem(problems) is not None:
        fns = {name: generation_fn(problems[name], strategies[name]) for name in names}
        return lambda states: {name: fns[name](st) for name, st in states.items()}
    halves = {name: _ask_tell(problems[name], strategies[name]) for name in names}
    evaluate = rollout.make_evaluate_arms([problems[n].spec for n in names], problems[names[0]].in_axes)

    def generation(states):
        asked = {name: halves[name][0](states[name]) for name in names}
        metrics = evaluate([(problems[n].model, problems[n].variants, asked[n].params, asked[n].keys) for n in names])
        return {n: halves[n][1](states[n], asked[n], m) for n, m in zip(names, metrics)}

    return generation


def sweep_program(sweep: config_lib.SweepConfig, one_scan: bool = True) -> tuple[Callable, dict, str]:
    """One generation of every arm of `sweep`, jitted as `run_sweep` builds it, with the arms' initial
    states and the backend chosen for the batch of all arms: (generation, {arm: EvoState}, backend).
    For timing the program alone (`mjx-fable bench --part sweep`); nothing is written. Call it inside
    `physics.device(backend)`."""
    arms = [_Arm(name, cfg, Path()) for name, cfg in sweep.arms]
    backend = arms_backend(arms)
    with physics.device(backend):
        problems = {a.name: build_problem(_with_backend(a.cfg, backend)) for a in arms}
        strategies = {a.name: make_strategy(a.cfg.evolve, problems[a.name].gspec.size) for a in arms}
        states = {a.name: init_state(problems[a.name], strategies[a.name], jax.random.key(a.cfg.evolve.seed))
                  for a in arms}
    return jax.jit(sweep_generation_fn(problems, strategies, one_scan)), states, backend


def make_generation(problem: Problem, strategy):
    """One generation of all S runs, jitted once: (EvoState) -> (EvoState, GenLog)."""
    return jax.jit(generation_fn(problem, strategy))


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
            raise config_lib.ConfigError(
                f"checkpoint {source}: missing array {name}; it was written by another config or by an older "
                "mjx_fable whose state had other fields (start a fresh run)"
            )
        arr = arrays[name]
        if arr.shape != np.shape(leaf):
            raise config_lib.ConfigError(f"checkpoint {source}: {name} has shape {arr.shape}, expected {np.shape(leaf)}")
        out.append(jnp.asarray(arr, dtype=jnp.asarray(leaf).dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


_GENERATION = "generations_done"


def _state_arrays(state: EvoState, prefix: str = "") -> dict[str, np.ndarray]:
    return {prefix + k: v for k, v in _flatten(state._replace(key=jax.random.key_data(state.key))).items()}


CHECKPOINT_FILE = "checkpoint.npz"


def has_checkpoint(out: Path) -> bool:
    """Whether `out` holds a checkpoint (the newest or the kept previous one)."""
    npz = Path(out) / CHECKPOINT_FILE
    return npz.exists() or files.previous_path(npz).exists()


_IDENTITY = "run_identity"
_SEEDS = "run_seeds"


def run_identity(arms: list[tuple[str, config_lib.ExperimentConfig]]) -> str:
    """The identity a checkpoint carries: the SHA-256 of a run's resolved configs, (arm name, config) per
    arm ("" for a single run), with evolve.generations left out (a run extended by raising it stays the
    same run). A resume compares it with the folder's config.yaml / sweep.yaml, so another run's
    checkpoint (another seed or config), or a config edited after the run began, is refused instead of
    continued."""
    doc = [[name, config_lib.to_dict(cfg)] for name, cfg in arms]
    for _, d in doc:
        d["evolve"].pop("generations")
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def run_seeds(arms: list[tuple[str, config_lib.ExperimentConfig]]) -> list[int]:
    """evolve.seed of every arm, named beside the identity in a refusal."""
    return [cfg.evolve.seed for _, cfg in arms]


def save_checkpoint(out: Path, state: EvoState | dict[str, EvoState], generation: int,
                    identity: str | None = None, seeds: list[int] = ()) -> None:
    """One checksummed file: the state's arrays by tree path, the number of generations done and the
    run's identity (run_identity, run_seeds).

    `state` is one run's EvoState, or {arm name: EvoState} for a sweep (arrays prefixed "<arm>/"). The
    file is verified after writing; the one it replaces stays as checkpoint.prev.npz (files.save_npz).
    """
    states = state if isinstance(state, dict) else {"": state}
    arrays = {}
    for name, st in states.items():
        arrays.update(_state_arrays(st, f"{name}/" if name else ""))
    arrays[_GENERATION] = np.asarray(generation)
    if identity is not None:
        arrays[_IDENTITY] = np.asarray(identity)
        arrays[_SEEDS] = np.asarray(list(seeds), np.int64)
    files.save_npz(Path(out) / CHECKPOINT_FILE, arrays, keep_previous=True)


def _warn(message: str) -> None:
    print(f"mjx-fable: warning: {message}", file=sys.stderr)


def _note(message: str) -> None:
    print(f"mjx-fable: note: {message}", file=sys.stderr)


def load_checkpoint(out: Path, template: EvoState | dict[str, EvoState], warn: Callable[[str], None] = _warn,
                    identity: str | None = None, seeds: list[int] = (), saved: Path | None = None,
                    ) -> tuple[EvoState | dict[str, EvoState], int, bool]:
    """Read `save_checkpoint`'s file into the structure of `template` (one EvoState or {arm: EvoState}):
    (state, generations done, whether it carried its run's identity). An unreadable newest checkpoint
    falls back to the previous one (`warn` says so); one of a newer format is refused (files.load_npz).
    With `identity`, a checkpoint of another run (run_identity of the config `saved` holds) is refused;
    one written before checkpoints carried an identity is read, with a warning."""
    npz = Path(out) / CHECKPOINT_FILE
    if not has_checkpoint(out):
        raise FileNotFoundError(f"--resume: no checkpoint in {out} (expected {CHECKPOINT_FILE})")
    arrays, used = files.load_npz(npz, "checkpoint", fallback=True, warn=warn)
    if _GENERATION not in arrays:
        raise config_lib.ConfigError(f"checkpoint {used}: no {_GENERATION} entry; not written by mjx-fable evolve")
    stored, stored_seeds = arrays.pop(_IDENTITY, None), arrays.pop(_SEEDS, None)
    if identity is not None and stored is None:
        warn(f"checkpoint {used} carries no run identity (written by an older mjx_fable): it cannot be checked "
             f"against {saved or 'the config'}")
    elif identity is not None and str(stored) != identity:
        theirs = "" if stored_seeds is None else f", evolve.seed {', '.join(map(str, stored_seeds.tolist()))}"
        raise files.FileError(
            f"checkpoint {used}: belongs to another run (config {str(stored)[:12]}{theirs}) than {saved or 'this one'} "
            f"(config {identity[:12]}, evolve.seed {', '.join(map(str, seeds))}): copied from another run, or the "
            "config edited after the run began; put the run's own files back, or start a fresh run elsewhere")
    templates = template if isinstance(template, dict) else {"": template}
    states = {}
    for name, tpl in templates.items():
        prefix = f"{name}/" if name else ""
        tmpl = tpl._replace(key=jax.random.key_data(tpl.key))
        mine = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)} if prefix else arrays
        state = _unflatten(tmpl, mine, used)
        states[name] = state._replace(key=jax.random.wrap_key_data(state.key))
    done = int(arrays[_GENERATION])
    return (states if isinstance(template, dict) else states[""]), done, stored is not None


# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Result:
    out: Path
    generations: int
    best_distance: np.ndarray  # (S,)
    best_genome: list[dict[str, float]]  # per run
    wall_s: float
    best_generation: list = dataclasses.field(default_factory=list)  # (S,) where each run's best was scored, or None
    physics: list = dataclasses.field(default_factory=list)  # the physics engine(s) its generations stepped
    resumed_at: int = 0  # the generation this process resumed from (0: it ran them all); wall_s is this process's


def _num(x) -> float | None:
    """A JSON number, or null for NaN/inf (strict JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def _best_genome_doc(problem: Problem, state: EvoState, done: int, scored: np.ndarray) -> dict:
    """best_genome.json after `done` generations: per run its best genome, its results and `generation`,
    the generation that scored it (`scored`, -1: none yet, null)."""
    runs = []
    for r in range(problem.cfg.evolve.n_runs):
        x = np.asarray(state.best_x[r], np.float64)  # the scored float32 values, exactly representable
        runs.append(
            {
                "run": r,
                "generation": int(scored[r]) if scored[r] >= 0 else None,
                "distance_m": _num(state.best_distance[r]),
                "rmse_rad": _num(state.best_rmse[r]),
                "rmse_window_rad": _num(state.best_rmse_window[r]),
                "params": genome.as_dict(problem.gspec, x),
            }
        )
    return {
        "experiment": problem.cfg.name,
        "generations_done": done,
        "evolve_pid": problem.cfg.evolve.evolve_pid,
        "pid": config_lib.to_dict(problem.cfg.pid) if not problem.cfg.evolve.evolve_pid else "evolved",
        "runs": runs,
    }


class _Arm(NamedTuple):
    """One evolution of a run folder: a single run (name "", files at the top) or one arm of a sweep."""

    name: str
    cfg: config_lib.ExperimentConfig
    folder: Path


def _generations(cfg) -> int:
    return (cfg.arms[0][1] if isinstance(cfg, config_lib.SweepConfig) else cfg).evolve.generations


def _with_generations(cfg, n: int):
    """`cfg` (an ExperimentConfig or a SweepConfig, every arm) with evolve.generations = n."""
    if isinstance(cfg, config_lib.SweepConfig):
        return dataclasses.replace(cfg, arms=tuple((a, _with_generations(c, n)) for a, c in cfg.arms))
    return dataclasses.replace(cfg, evolve=dataclasses.replace(cfg.evolve, generations=n))


# Files that make a folder another kind of output than the one being started (a run, a sweep, a study).
_FOREIGN = {"config.yaml": ("sweep.yaml", "study.yaml", "stages.json", "compare.json"),
            "sweep.yaml": ("config.yaml", "study.yaml", "stages.json", "compare.json")}


def _check_resume(out: Path, saved_file: Path, resume: bool, load_saved: Callable[[], object], wanted) -> bool:
    """Whether `out` may take this run: a fresh run needs a folder without a checkpoint (a folder whose run
    never checkpointed a generation holds nothing a resume would keep, and is started over) and without
    another kind of output; a resume needs the saved config to equal `wanted`, except that
    evolve.generations may be raised (then True: the saved config is rewritten with the new count)."""
    if not resume:
        if has_checkpoint(out):
            raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        foreign = [n for n in _FOREIGN[saved_file.name] if (out / n).is_file()]
        if foreign:
            raise FileExistsError(f"{out} holds {foreign[0]} of another run, sweep or study; choose another --out")
        return False
    if not saved_file.is_file():
        raise FileNotFoundError(f"--resume: {saved_file} not found; nothing to resume in {out}")
    saved = load_saved()
    if saved == wanted:
        return False
    old, new = _generations(saved), _generations(wanted)
    if _with_generations(saved, new) == wanted:
        if new > old:
            return True
        raise config_lib.ConfigError(f"--resume: evolve.generations can be raised on resume, not lowered "
                                     f"(saved in {saved_file}: {old}, asked: {new})")
    raise config_lib.ConfigError(
        f"--resume: the config differs from the one saved in {saved_file}; resume with the same config (or without "
        "--config/overrides, which loads the saved one); only evolve.generations may be raised"
    )


STUDY_FILE = "study.yaml"  # (study.records.STUDY_FILE: a study folder's marker)


def _is_arm_folder(out: Path) -> bool:
    """Whether `out` is an arm folder of a sweep's output: its parent holds the sweep's sweep.yaml (naming
    `out` among its arms) and its checkpoint. (A config file named sweep.yaml beside a run is none.)"""
    saved = out.parent / SWEEP_FILE
    if not (saved.is_file() and has_checkpoint(out.parent)):
        return False
    try:
        return out.name in dict(config_lib.load_sweep(saved).arms)
    except config_lib.ConfigError:
        return False


def _check_saved(out: Path, saved_file: Path, resume: bool, in_study: bool = False) -> None:
    """Before the lock creates the folder: a resume needs a saved config; a folder inside a study (its
    evolution, written only by `reproduce` itself: `in_study`) or an arm of a sweep (written with its
    sweep) is refused, fresh or resumed: an evolve there would change results the study or the sweep
    has already used."""
    out_abs = Path(out).absolute()
    for above in out_abs.parents:
        if (above / STUDY_FILE).is_file() and not in_study:
            raise config_lib.ConfigError(
                f"{out} lies inside the study {above} (its {STUDY_FILE}): a study's evolution is written only by "
                f"`mjx-fable reproduce --out {above}`, whose later stages use it; choose a folder outside it")
    if _is_arm_folder(out_abs):
        raise config_lib.ConfigError(
            f"{out} is the arm {out_abs.name} of the sweep {out_abs.parent}: its files are written with the sweep's; "
            f"continue the sweep with `mjx-fable evolve --out {out_abs.parent} --resume`, or choose another folder")
    if resume and not saved_file.is_file():
        raise FileNotFoundError(f"--resume: {saved_file} not found; nothing to resume in {out}")


def _log_row(g: int, cfg: config_lib.ExperimentConfig, state: EvoState, log: GenLog, wall: float) -> dict:
    row = {
        "generation": g,
        "best_distance": float(np.max(log.distance)),
        "mean_distance": float(np.mean(log.distance)),
        "best_so_far": float(np.max(np.asarray(state.best_distance))),
        "best_rmse": _num(np.asarray(log.rmse).reshape(-1)[np.argmax(log.distance)]),
        "best_rmse_window": _num(np.asarray(log.rmse_window).reshape(-1)[np.argmax(log.distance)]),
        "n_rfs_max": int(np.max(log.n_rfs_max)),  # receptive fields of the fullest leg (0 under pid)
        "overflow": int(np.sum(log.overflow)),  # LWPR updates that wanted a new field while all K slots were full
        "std": float(np.mean(log.std)),
        "invalid": int(np.sum(log.invalid)),
        "not_told": int(np.sum(~np.asarray(log.told))),  # runs whose generation had no valid rollout
        "fallen": int(np.sum(log.fallen)),
        "wall_s": round(wall, 3),
    }
    if cfg.evolve.n_runs > 1:
        row["best_distance_per_run"] = np.max(log.distance, axis=1).round(5).tolist()
    return row


INDIVIDUALS_FILE = "individuals.jsonl"
INDIVIDUALS_KEYS = ("generation", "x", "distance", "rmse", "rmse_window", "invalid", "fallen")


def _individuals_row(g: int, log: GenLog) -> dict:
    """Every individual a generation scored: its physical genome exactly as scored (float32 values, which
    JSON's shortest float64 repr gives back bit for bit) and its results, arrays shaped (S, P[, n])."""
    return {
        "generation": g,
        "x": np.asarray(log.x, np.float64).tolist(),
        "distance": [[_num(v) for v in r] for r in np.asarray(log.distance)],
        "rmse": [[_num(v) for v in r] for r in np.asarray(log.rmse)],
        "rmse_window": [[_num(v) for v in r] for r in np.asarray(log.rmse_window)],
        "invalid": np.asarray(log.invalid).tolist(),
        "fallen": np.asarray(log.fallen).tolist(),
    }


def load_individuals(folder: str | Path) -> dict[str, np.ndarray]:
    """An arm's individuals.jsonl as arrays with leading (generation, run, individual): x (G, S, P, n)
    float32 and distance, rmse, rmse_window (float64, NaN for null), invalid, fallen (bool), generation (G,)."""
    path = Path(folder) / INDIVIDUALS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no individuals log (runs made before it existed keep only best_genome.json)")
    rows = files.read_jsonl(path, "individuals log", keys=INDIVIDUALS_KEYS)
    if not rows:
        raise files.FileError(f"individuals log {path}: holds no generation")
    shapes = {np.shape(row["x"])[:2] for row in rows}
    if len(shapes) != 1 or any(np.ndim(row["x"]) != 3 for row in rows):
        raise files.FileError(f"individuals log {path}: rows of different shapes {sorted(shapes)} (written by another config?)")

    def col(name, dtype):
        return np.asarray([[[np.nan if v is None else v for v in r] for r in row[name]] if dtype is np.float64
                           else row[name] for row in rows], dtype)

    return {
        "generation": np.asarray([row["generation"] for row in rows]),
        "x": np.asarray([row["x"] for row in rows], np.float32),
        "distance": col("distance", np.float64),
        "rmse": col("rmse", np.float64),
        "rmse_window": col("rmse_window", np.float64),
        "invalid": col("invalid", bool),
        "fallen": col("fallen", bool),
    }


def top_individuals(folder: str | Path, run: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k best valid individuals run `run` of an arm ever scored, best first, identical genomes once:
    (x (k', n) float32, distance (k',), generation (k',)), k' <= k."""
    ind = load_individuals(folder)
    n_runs = ind["x"].shape[1]
    if not 0 <= run < n_runs:
        raise config_lib.ConfigError(f"{folder}: run {run} not in [0, {n_runs})")
    x = ind["x"][:, run].reshape(-1, ind["x"].shape[-1])
    d = np.where(ind["invalid"][:, run], -np.inf, np.nan_to_num(ind["distance"][:, run], nan=-np.inf)).reshape(-1)
    gen = np.repeat(ind["generation"], ind["x"].shape[2])
    picked, seen = [], set()
    for i in np.argsort(-d, kind="stable"):
        if not np.isfinite(d[i]) or len(picked) == k:
            break
        if x[i].tobytes() not in seen:
            seen.add(x[i].tobytes())
            picked.append(i)
    return x[picked], d[picked], gen[picked]


def _scored_generations(folder: Path, state: EvoState, start: int) -> np.ndarray:
    """On resume: per run, the generation (< start) that scored the checkpoint's best, found in the
    individuals log (the same genome, as scored, and the same score); -1 where the log lacks it (a run
    begun before the log existed)."""
    n_runs = np.shape(state.best_fitness)[0]
    out = np.full(n_runs, -1)
    if not start or not (folder / INDIVIDUALS_FILE).is_file():
        return out
    ind = load_individuals(folder)
    best_x, best_d = np.asarray(state.best_x, np.float32), np.asarray(state.best_distance, np.float64)
    for r in range(min(n_runs, ind["x"].shape[1])):
        hit = np.all(ind["x"][:, r] == best_x[r], axis=-1) & (ind["distance"][:, r] == best_d[r])  # (G, P)
        rows = np.nonzero(np.any(hit, axis=1))[0]
        if rows.size:
            out[r] = int(ind["generation"][rows[0]])
    return out


def _trim_log(path: Path, start: int, complete: bool = True) -> None:
    """On resume: keep the log's lines of the generations the checkpoint covers (0 .. start-1), drop any
    later ones and a line cut off by a kill in mid-write, atomically. A log that lacks a covered
    generation (`complete`: every one must be there), or holds a damaged line before the end, is an error
    (nothing is rewritten)."""
    if not path.exists():
        raise files.FileError(f"log {path}: missing, but the checkpoint covers {start} generation(s)")
    rows = files.read_jsonl(path, "log", keys=("generation",), cut_last_ok=True)
    kept = [r for r in rows if r["generation"] < start]
    gens = [r["generation"] for r in kept]
    if (gens != list(range(start))) if complete else (gens != sorted(set(gens))):
        raise files.FileError(
            f"log {path}: holds generations {[r['generation'] for r in kept]}, but the checkpoint covers 0..{start - 1}; "
            "the log was edited or damaged (restore it, or start a fresh run)")
    if len(kept) != len(rows) or path.read_bytes()[-1:] not in (b"\n", b""):
        files.write_lines(path, kept)


def _run_arms(
    arms: list[_Arm],
    out: Path,
    resume: bool,
    write_config: Callable[[], None],
    progress: Callable[[int, int, dict], None] | None,
    extend: bool = False,
    one_scan: bool = True,
    started: Callable[[int, int], None] | None = None,
) -> dict[str, Result]:
    """Evolve every arm in lockstep: one jitted call per generation advances all of them.

    Arms may differ in genome, controller, population and runs; they share the generation count.
    Where they share the physics (`one_scan_problem`), their rollouts step in one scan
    (`sweep_generation_fn`), else (or without `one_scan`) one scan per arm, in series, and a note
    on stderr says why. Files: each arm's generations.jsonl / best_genome.json / config.yaml in its
    folder, one checkpoint for all of them in `out` (so a sweep resumes as one run). `extend`: a
    resume that raised evolve.generations rewrites the saved configs once the checkpoint has loaded.
    started(g, total) is called as each generation begins (its evaluation may take minutes).
    """
    t0 = time.perf_counter()
    backend = arms_backend(arms)
    with physics.device(backend):  # native on a GPU machine: the whole evolution on the host
        return _run_arms_on(arms, backend, out, resume, write_config, progress, t0, extend, one_scan, started)


def generation_batch(cfg: config_lib.ExperimentConfig) -> int:
    """Rollouts one generation of `cfg` evaluates: runs x population x variants (robots x frictions x
    evolve.fitness_draws)."""
    return (cfg.evolve.n_runs * cfg.evolve.population * cfg.variants.n_robots * len(cfg.variants.friction)
            * cfg.evolve.fitness_draws)


def arms_backend(arms: list[_Arm]) -> str:
    """The physics backend of a run of `arms` in one program: the stage rule (physics.choose) for the
    batch of all arms together where every arm says auto, else "mixed" (each arm keeps its own; the
    program stays on the default device)."""
    backends = {a.cfg.robot.backend for a in arms}
    if backends != {"auto"}:
        return backends.pop() if len(backends) == 1 else "mixed"
    sharded = any(a.cfg.evolve.shard for a in arms)
    return physics.choose("auto", sum(generation_batch(a.cfg) for a in arms), sharded)


def _with_backend(cfg: config_lib.ExperimentConfig, backend: str) -> config_lib.ExperimentConfig:
    """`cfg` stepping with `backend` (for building its problem only: files keep the config as given)."""
    if backend in ("mixed", cfg.robot.backend):
        return cfg
    return dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, backend=backend))


def _check_memory(arms: list[_Arm], problems: dict[str, Problem], backend: str) -> None:
    """ConfigError naming the population of the largest arm unless one generation of every arm (one call)
    fits the free memory of the device it runs on (memory.rollout_bytes per rollout; split over the
    devices when sharded)."""
    per = {a.name: memory.rollout_bytes(problems[a.name].spec) / (jax.device_count() if a.cfg.evolve.shard else 1)
           for a in arms}
    big = max(arms, key=lambda a: generation_batch(a.cfg) * per[a.name])
    key = f"arms.{big.name}.evolve.population" if big.name else "evolve.population"
    others = sum(generation_batch(a.cfg) * per[a.name] for a in arms if a is not big)
    memory.check(key, "one generation" + (f" of arm {big.name} (with the other arms beside it)" if others else ""),
                 generation_batch(big.cfg), per[big.name], physics.on_host(backend),
                 f"{key} (or evolve.n_runs, the variants)", extra_bytes=others,
                 parts=memory.rollout_parts(problems[big.name].spec))


def _run_arms_on(arms, backend, out, resume, write_config, progress, t0, extend=False, one_scan=True,
                 started=None) -> dict[str, Result]:
    # Every config problem surfaces here, before anything is written.
    problems = {a.name: build_problem(_with_backend(a.cfg, backend)) for a in arms}
    # The engine each arm steps ("mixed": each arm's own), returned in its Result for the caller's record.
    engines = {name: p.spec.with_backend(generation_batch(p.cfg)).backend for name, p in problems.items()}
    _check_memory(arms, problems, backend)  # before the strategies, whose states grow with the population
    strategies = {a.name: make_strategy(a.cfg.evolve, problems[a.name].gspec.size) for a in arms}
    for folder in dict.fromkeys([out, *(a.folder for a in arms)]):
        files.check_writable(folder)  # before compiling: a folder that cannot be written fails now
    states = {a.name: init_state(problems[a.name], strategies[a.name], jax.random.key(a.cfg.evolve.seed)) for a in arms}
    generations = arms[0].cfg.evolve.generations
    identity, seeds = run_identity([(a.name, a.cfg) for a in arms]), run_seeds([(a.name, a.cfg) for a in arms])
    start = 0
    # The generation that scored each run's best so far (-1: none), for best_genome.json.
    scored = {a.name: np.full(a.cfg.evolve.n_runs, -1) for a in arms}
    if not resume:
        for a in arms:
            files.atomic_write(a.folder / "config.yaml", config_lib.dump(a.cfg))
            for log in ("generations.jsonl", INDIVIDUALS_FILE):  # a fresh run owns its logs
                files.atomic_write(a.folder / log, "", kind=f"{files.kind_of(log)}-new")
        write_config()
    else:
        # Everything is checked before anything is written: the checkpoint is this run's, the logs cover it.
        saved = out / (SWEEP_FILE if arms[0].name else "config.yaml")
        states, start, identified = load_checkpoint(out, states, identity=identity, seeds=seeds, saved=saved)
        for a in arms:
            if identified and start and not (a.folder / INDIVIDUALS_FILE).exists():
                raise files.FileError(f"log {a.folder / INDIVIDUALS_FILE}: missing, but the checkpoint covers {start} "
                                      "generation(s); restore it (it is never recreated partial), or start a fresh run")
        for a in arms:  # drop log lines written after the checkpoint (a kill between log and checkpoint)
            _trim_log(a.folder / "generations.jsonl", start)
            if (a.folder / INDIVIDUALS_FILE).exists():  # (runs begun before it existed log from their resume on)
                _trim_log(a.folder / INDIVIDUALS_FILE, start, complete=identified)
            scored[a.name] = _scored_generations(a.folder, states[a.name], start)
            if start and not (a.folder / "best_genome.json").is_file():  # deleted: restored from the checkpoint
                files.write_json(a.folder / "best_genome.json",
                                 _best_genome_doc(problems[a.name], states[a.name], start, scored[a.name]))
        if extend:  # evolve.generations raised on resume: the run's configs record the new count
            for a in arms:
                files.atomic_write(a.folder / "config.yaml", config_lib.dump(a.cfg))
            write_config()
    if len(arms) > 1:
        reason = one_scan_problem(problems) if one_scan else "one scan per arm asked for"
        # Native (a host engine) steps each arm on its own by design, the CPU's default: no note there.
        host = all(physics.ENGINES[p.spec.with_backend(generation_batch(p.cfg)).backend].host for p in problems.values())
        if reason is not None and not (one_scan and host):
            _note(f"sweep arms {', '.join(a.name for a in arms)}: each arm's rollouts in its own scan, one after "
                  f"the other ({reason})")
    generation = jax.jit(sweep_generation_fn(problems, strategies, one_scan))

    for g in range(start, generations):
        if started is not None:
            started(g, generations)
        tg = time.perf_counter()
        outs = generation(states)
        for name, (st, _) in outs.items():
            scored[name] = np.where(np.asarray(st.best_fitness) < np.asarray(states[name].best_fitness), g, scored[name])
        states = {name: st for name, (st, _) in outs.items()}
        logs = jax.device_get({name: lg for name, (_, lg) in outs.items()})
        wall = time.perf_counter() - tg
        rows = {}
        try:
            for a in arms:
                state, log = states[a.name], logs[a.name]
                rows[a.name] = row = _log_row(g, a.cfg, state, log, wall)
                files.append_line(a.folder / "generations.jsonl", row)
                files.append_line(a.folder / INDIVIDUALS_FILE, _individuals_row(g, log))
                files.write_json(a.folder / "best_genome.json", _best_genome_doc(problems[a.name], state, g + 1,
                                                                                 scored[a.name]))
            save_checkpoint(out, states if arms[0].name else states[""], g + 1, identity, seeds)
        except files.FileError as e:
            raise files.FileError(
                f"{e}. Generation {g} is lost, the {g} before it are safe in {out / CHECKPOINT_FILE} (or its .prev); "
                "make room and continue with --resume") from None
        if progress is not None:
            progress(g + 1, generations, rows)

    # The figure is drawn when the run ends (a resume with nothing left to run keeps the one it has).
    for a in arms:
        if start < generations or not (a.folder / f"{FITNESS_FIGURE}.png").is_file():
            write_fitness_figure(a.folder, a.name or a.cfg.name)
    wall = time.perf_counter() - t0
    return {
        a.name: Result(
            out=a.folder,
            generations=generations,
            best_distance=np.asarray(states[a.name].best_distance),
            best_genome=_best_genome_doc(problems[a.name], states[a.name], generations, scored[a.name])["runs"],
            wall_s=wall,
            best_generation=[int(g) if g >= 0 else None for g in scored[a.name]],
            physics=[engines[a.name]],
            resumed_at=start,
        )
        for a in arms
    }


# ---------------------------------------------------------------------------------------------
# The summary of a finished evolution (read back from its logs, so a resumed run's covers every generation)


FITNESS_FIGURE = "fitness"  # fitness.png + fitness.csv in each run or arm folder


def fitness_history(folder: str | Path) -> dict[str, np.ndarray]:
    """Per logged generation of a run (or arm) folder: "generation" (G,) and each run's "best" and "mean"
    score over its population (S, G; the score is the fitness, a distance; an invalid individual counts 0
    as in the log). From individuals.jsonl where it covers every generation of generations.jsonl, else from
    generations.jsonl (the best per run; the mean there is over all runs, so per run only for one run)."""
    folder = Path(folder)
    rows = files.read_jsonl(folder / "generations.jsonl", "log", keys=("generation", "best_distance", "mean_distance"))
    gens = np.asarray([r["generation"] for r in rows], int)
    num = lambda v: np.nan if v is None else float(v)  # noqa: E731
    if (folder / INDIVIDUALS_FILE).is_file():
        ind = load_individuals(folder)
        if ind["generation"].tolist() == gens.tolist():
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN run: NaN, a gap
                return {"generation": gens, "best": np.nanmax(ind["distance"], axis=2).T,
                        "mean": np.nanmean(ind["distance"], axis=2).T}
    if rows and "best_distance_per_run" in rows[0]:
        best = np.asarray([[num(v) for v in r["best_distance_per_run"]] for r in rows], np.float64).T
        return {"generation": gens, "best": best, "mean": np.full_like(best, np.nan)}
    return {"generation": gens, "best": np.asarray([[num(r["best_distance"]) for r in rows]]),
            "mean": np.asarray([[num(r["mean_distance"]) for r in rows]])}


def write_fitness_figure(folder: str | Path, title: str) -> dict[str, np.ndarray]:
    """fitness.png + fitness.csv in `folder` (plots.evolution_fitness of fitness_history); returns the history."""
    history = fitness_history(folder)
    if history["generation"].size:
        plots.evolution_fitness(history["generation"], history["best"], history["mean"], Path(folder) / FITNESS_FIGURE,
                                title=title)
    return history


def run(
    cfg: config_lib.ExperimentConfig,
    out: str | Path,
    resume: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
    started: Callable[[int, int], None] | None = None,
) -> Result:
    """Run (or resume) an evolution into folder `out`. progress(done, total, row) after each generation,
    started(g, total) as each begins.

    The folder is locked for the whole run (files.folder_lock: a second writer is refused). A resume
    needs the saved config, except that evolve.generations may be raised (the run is extended and its
    config.yaml records the new count)."""
    out = Path(out)
    config_path = out / "config.yaml"
    _check_saved(out, config_path, resume)
    with files.folder_lock(out):  # one writer per folder, for the whole run
        extend = _check_resume(out, config_path, resume, lambda: config_lib.load(config_path), cfg)
        report = None if progress is None else (lambda done, total, rows: progress(done, total, rows[""]))
        return _run_arms([_Arm("", cfg, out)], out, resume, lambda: None, report, extend, started=started)[""]


SWEEP_FILE = "sweep.yaml"


def run_sweep(
    sweep: config_lib.SweepConfig,
    out: str | Path,
    resume: bool = False,
    progress: Callable[[int, int, dict], None] | None = None,
    one_scan: bool = True,
    started: Callable[[int, int], None] | None = None,
    in_study: bool = False,
) -> dict[str, Result]:
    """Run (or resume) a sweep of named arms into `out`: `out/sweep.yaml`, `out/checkpoint.npz` and one
    folder per arm (`out/<arm>/`: config.yaml, generations.jsonl, best_genome.json, readable on its own,
    e.g. by `mjx-fable evaluate out/<arm>`). progress(done, total, {arm: row}) after each generation.
    Locked and resumed (evolve.generations raised in every arm included) as `run`. The arms' rollouts
    step in one scan where they can (`one_scan_problem`); `one_scan=False` keeps one scan per arm (the
    same results: `mjx-fable bench --part sweep` times both). `in_study`: the sweep is a study's evolution,
    run by `reproduce` (a folder inside a study is refused otherwise)."""
    out = Path(out)
    sweep_path = out / SWEEP_FILE
    _check_saved(out, sweep_path, resume, in_study)
    with files.folder_lock(out):  # one writer per folder (the arms' folders are inside it), for the whole run
        extend = _check_resume(out, sweep_path, resume, lambda: config_lib.load_sweep(sweep_path), sweep)
        arms = [_Arm(name, cfg, out / name) for name, cfg in sweep.arms]
        return _run_arms(arms, out, resume, lambda: files.atomic_write(sweep_path, config_lib.dump_sweep(sweep)),
                         progress, extend, one_scan, started)
