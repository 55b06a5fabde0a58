"""The evolution loop: evosax ask -> decode -> one jitted evaluation -> tell, S runs in lockstep.

The unit is a batch of `n_runs` independent strategy states (docs/architecture.md, "The sweep axis"): one vmapped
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

What a generation evaluates (the robot, its variants, the decoding and the jitted evaluator) is
`mjx_fable.problem`'s; what a run leaves in its folder (config, logs, best genome, checkpoint, resume,
the fitness figure) is `mjx_fable.runfolder`'s. This module is the loop between them.
"""

import dataclasses
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from evosax import algorithms as evosax_algorithms
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mjx_fable import cluster as cluster_lib
from mjx_fable import config as config_lib
from mjx_fable import files, genome, memory, physics, robot, rollout, runfolder
from mjx_fable import problem as problem_lib

STRATEGIES = config_lib.STRATEGIES  # evosax class names usable in `evolve.strategy`
INVALID_FITNESS = 1e6  # m of "negative distance"; worse than any walk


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


def init_state(problem: problem_lib.Problem, strategy, key: jax.Array) -> EvoState:
    cfg = problem.cfg.evolve
    params = strategy_params(strategy, cfg)
    mean = jnp.asarray(problem_lib.initial_mean(problem.cfg, problem.gspec))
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


def _ask_tell(problem: problem_lib.Problem, strategy):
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
        params_sp = jax.vmap(lambda xx: problem_lib.physical_population_to_params(problem, xx))(x)  # leading (S, P)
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


def generation_fn(problem: problem_lib.Problem, strategy):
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


def one_scan_problem(problems: dict[str, problem_lib.Problem]) -> str | None:
    """Why a sweep's arms cannot evaluate in one scan (`sweep_generation_fn`), or None where they can:
    rollout.one_scan_problem of their specs (one model, one engine on the JAX device, one length), and
    no arm sharded (each splits its own population over the devices)."""
    if len(problems) < 2:
        return "one arm"
    sharded = [name for name, p in problems.items() if p.cfg.evolve.shard]
    if sharded:
        return f"arms.{sharded[0]}.evolve.shard splits its own population over the devices"
    return rollout.one_scan_problem([p.spec for p in problems.values()])


def sweep_generation_fn(problems: dict[str, problem_lib.Problem], strategies: dict, one_scan: bool = True):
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
    arms = [runfolder.Arm(name, cfg, Path()) for name, cfg in sweep.arms]
    backend = arms_backend(arms)
    with physics.device(backend):
        problems = {a.name: problem_lib.build_problem(_with_backend(a.cfg, backend)) for a in arms}
        strategies = {a.name: make_strategy(a.cfg.evolve, problems[a.name].gspec.size) for a in arms}
        states = {a.name: init_state(problems[a.name], strategies[a.name], jax.random.key(a.cfg.evolve.seed))
                  for a in arms}
    return jax.jit(sweep_generation_fn(problems, strategies, one_scan)), states, backend


def _local_part(problem: problem_lib.Problem, cl: cluster_lib.Cluster) -> tuple[Callable, int]:
    """This process's share of a generation of `problem` (cluster.Cluster.part of its S x P x V rollouts,
    flattened run-major, padded to Cluster.chunk with copies of its last rollout): (jitted
    part(asked) -> Metrics with leading chunk, the total). Each rollout gets the individual, variant and
    noise key it has in `problem.evaluate` (the run's key split over the variants), on its own copy of
    the model (rollout.make_evaluate_flat), so the parts put together are that evaluation's rollouts."""
    cfg = problem.cfg.evolve
    n_var = problem.variants.hip_damping.shape[0]
    shape = (cfg.n_runs, cfg.population, n_var)
    total = int(np.prod(shape))
    lo, hi = cl.part(total)
    idx = np.minimum(np.arange(lo, lo + cl.chunk(total)), hi - 1 if hi > lo else total - 1)
    s_i, p_i, v_i = np.unravel_index(idx, shape)
    # The unbatched model (each rollout writes its own variant into it) and this share's variants: the
    # same every generation.
    model = physics.to_device(problem.spec.backend, physics.put_model(robot.load_model(problem.cfg.robot)))
    variants = jax.tree.map(lambda a: a[v_i], problem.variants)
    evaluate = rollout.make_evaluate_flat(problem.spec)

    def part(asked: _Asked) -> rollout.Metrics:
        keys = jax.vmap(lambda k: jax.random.split(k, n_var))(asked.keys)[s_i, v_i]
        params = jax.tree.map(lambda a: a[s_i, p_i], asked.params)
        return evaluate(model, variants, params, keys)[0]

    return jax.jit(part), total


def _strong(tree):
    """`tree` with every weakly typed leaf made strong (same dtype; typed PRNG keys as they are)."""
    def one(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) or not getattr(x, "weak_type", False):
            return x
        return jax.lax.convert_element_type(x, x.dtype)

    return jax.tree.map(one, tree)


def cluster_generation_fn(problems: dict[str, problem_lib.Problem], strategies: dict, cl: cluster_lib.Cluster):
    """One generation of every arm over the processes of `cl`: ({arm: EvoState}) -> {arm: (EvoState, GenLog)}.

    Every process asks (the same states give the same asks), evaluates its share of each arm's rollouts
    (`_local_part`), gathers all shares (cluster.Cluster.gather) and tells: the states stay equal on every
    process. Three jitted programs around one gather per arm, instead of `sweep_generation_fn`'s one; the
    rollouts are the same, the metrics equal up to the rounding of another batch layout (docs/decisions.md,
    "Many processes")."""
    names = list(problems)
    halves = {n: _ask_tell(problems[n], strategies[n]) for n in names}
    ask = jax.jit(lambda states: {n: halves[n][0](states[n]) for n in names})
    # The states come back strongly typed, as process 0's broadcast hands them over (numpy arrays): the
    # programs then see one type signature from the first generation on and compile once.
    tell = jax.jit(lambda states, asked, metrics: _strong(
        {n: halves[n][1](states[n], asked[n], metrics[n]) for n in names}))
    parts = {n: _local_part(problems[n], cl) for n in names}

    def generation(states):
        asked = ask(states)
        metrics = {}
        for n in names:
            part, total = parts[n]
            cfg = problems[n].cfg.evolve
            full = cl.gather(part(asked[n]), total)
            metrics[n] = jax.tree.map(lambda a: a.reshape((cfg.n_runs, cfg.population, -1) + a.shape[1:]), full)
        return tell(states, asked, metrics)

    return generation


def make_generation(problem: problem_lib.Problem, strategy):
    """One generation of all S runs, jitted once: (EvoState) -> (EvoState, GenLog)."""
    return jax.jit(generation_fn(problem, strategy))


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


def _run_arms(
    arms: list[runfolder.Arm],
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


def arms_backend(arms: list[runfolder.Arm]) -> str:
    """The physics backend of a run of `arms` in one program: the stage rule (physics.choose) for the
    batch of all arms together where every arm says auto, else "mixed" (each arm keeps its own; the
    program stays on the default device)."""
    backends = {a.cfg.robot.backend for a in arms}
    if backends != {"auto"}:
        return backends.pop() if len(backends) == 1 else "mixed"
    sharded = any(a.cfg.evolve.shard for a in arms)
    return physics.choose("auto", sum(problem_lib.generation_batch(a.cfg) for a in arms), sharded)


def _with_backend(cfg: config_lib.ExperimentConfig, backend: str) -> config_lib.ExperimentConfig:
    """`cfg` stepping with `backend` (for building its problem only: files keep the config as given).
    "mixed": each arm its own engine, in a program on the default device, where an auto arm steps
    with what runs there (physics.resolve: native on a CPU, MJX on an accelerator)."""
    if backend == "mixed":
        backend = physics.resolve(cfg.robot.backend, sharded=cfg.evolve.shard)
    if backend == cfg.robot.backend:
        return cfg
    return dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, backend=backend))


def _check_memory(arms: list[runfolder.Arm], problems: dict[str, problem_lib.Problem], backend: str) -> None:
    """ConfigError naming the population of the largest arm unless one generation of every arm (one call)
    fits the free memory of the device it runs on (memory.rollout_bytes per rollout; split over the
    devices when sharded)."""
    per = {a.name: memory.rollout_bytes(problems[a.name].spec) / (jax.device_count() if a.cfg.evolve.shard else 1)
           for a in arms}
    big = max(arms, key=lambda a: problem_lib.generation_batch(a.cfg) * per[a.name])
    key = f"arms.{big.name}.evolve.population" if big.name else "evolve.population"
    others = sum(problem_lib.generation_batch(a.cfg) * per[a.name] for a in arms if a is not big)
    memory.check(key, "one generation" + (f" of arm {big.name} (with the other arms beside it)" if others else ""),
                 problem_lib.generation_batch(big.cfg), per[big.name], physics.on_host(backend),
                 f"{key} (or evolve.n_runs, the variants)", extra_bytes=others,
                 parts=memory.rollout_parts(problems[big.name].spec))


def _run_arms_on(arms, backend, out, resume, write_config, progress, t0, extend=False, one_scan=True,
                 started=None) -> dict[str, Result]:
    # Every config problem surfaces here, before anything is written.
    problems = {a.name: problem_lib.build_problem(_with_backend(a.cfg, backend)) for a in arms}
    # The engine each arm steps ("mixed": each arm's own), returned in its Result for the caller's record.
    engines = {name: p.spec.backend for name, p in problems.items()}
    _check_memory(arms, problems, backend)  # before the strategies, whose states grow with the population
    strategies = {a.name: make_strategy(a.cfg.evolve, problems[a.name].gspec.size) for a in arms}
    cl = cluster_lib.current()
    if cl.writer:
        for folder in dict.fromkeys([out, *(a.folder for a in arms)]):
            files.check_writable(folder)  # before compiling: a folder that cannot be written fails now
    states = {a.name: init_state(problems[a.name], strategies[a.name], jax.random.key(a.cfg.evolve.seed)) for a in arms}
    generations = arms[0].cfg.evolve.generations
    identity, seeds = runfolder.run_identity([(a.name, a.cfg) for a in arms]), runfolder.run_seeds([(a.name, a.cfg) for a in arms])
    # The generation that scored each run's best so far (-1: none), for best_genome.json. Only the writer
    # opens the folder; the others get what it read (cluster.Cluster.broadcast).
    states, start, scored = _open_on_writer(cl, lambda: runfolder.open_run(
        arms, out, resume, extend, write_config, problems, states, identity, seeds),
        (states, 0, {a.name: np.full(a.cfg.evolve.n_runs, -1) for a in arms}))
    if len(arms) > 1:
        reason = one_scan_problem(problems) if one_scan else "one scan per arm asked for"
        # Native (a host engine) steps each arm on its own by design, the CPU's default: no note there.
        host = all(physics.ENGINES[p.spec.backend].host for p in problems.values())
        if reason is not None and not (one_scan and host):
            runfolder.note(f"sweep arms {', '.join(a.name for a in arms)}: each arm's rollouts in its own scan, one after "
                  f"the other ({reason})")
    if cl.active:
        generation = cluster_generation_fn(problems, strategies, cl)
    else:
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
        rows = {a.name: runfolder.log_row(g, a.cfg, states[a.name], logs[a.name], wall) for a in arms}
        if not cl.writer:
            continue
        try:
            for a in arms:
                state, log, row = states[a.name], logs[a.name], rows[a.name]
                files.append_line(a.folder / "generations.jsonl", row)
                files.append_line(a.folder / runfolder.INDIVIDUALS_FILE, runfolder.individuals_row(g, log))
                files.write_json(a.folder / "best_genome.json", runfolder.best_genome_doc(problems[a.name], state, g + 1,
                                                                                 scored[a.name]))
            runfolder.save_checkpoint(out, states if arms[0].name else states[""], g + 1, identity, seeds)
        except files.FileError as e:
            raise files.FileError(
                f"{e}. Generation {g} is lost, the {g} before it are safe in {out / runfolder.CHECKPOINT_FILE} (or its .prev); "
                "make room and continue with --resume") from None
        if progress is not None:
            progress(g + 1, generations, rows)

    # The figure is drawn when the run ends (a resume with nothing left to run keeps the one it has).
    for a in arms if cl.writer else ():
        if start < generations or not (a.folder / f"{runfolder.FITNESS_FIGURE}.png").is_file():
            runfolder.write_fitness_figure(a.folder, a.name or a.cfg.name)
    wall = time.perf_counter() - t0
    return {
        a.name: Result(
            out=a.folder,
            generations=generations,
            best_distance=np.asarray(states[a.name].best_distance),
            best_genome=runfolder.best_genome_doc(problems[a.name], states[a.name], generations, scored[a.name])["runs"],
            wall_s=wall,
            best_generation=[int(g) if g >= 0 else None for g in scored[a.name]],
            physics=[engines[a.name]],
            resumed_at=start,
        )
        for a in arms
    }


def _open_on_writer(cl: cluster_lib.Cluster, open_run: Callable[[], tuple], fresh: tuple) -> tuple:
    """(states, generations done, scored) as `open_run` gives them on the writer, on every process of `cl`.
    A writer that fails tells the others first, so they stop with a line instead of waiting."""
    if not cl.active:
        return open_run()
    if cl.writer:
        try:
            opened = open_run()
        except BaseException:
            cl.broadcast(np.asarray(0))
            raise
        cl.broadcast(np.asarray(1))
    elif not int(cl.broadcast(np.asarray(0))):
        raise cluster_lib.ClusterError("process 0 could not open the run's folder (its error says why); "
                                       f"process {cl.process_id} stops too")
    states, start, scored = cl.broadcast(opened if cl.writer else fresh)
    return states, int(start), scored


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
    report = None if progress is None else (lambda done, total, rows: progress(done, total, rows[""]))
    if not cluster_lib.current().writer:  # a cluster's other processes never touch the folder
        return _run_arms([runfolder.Arm("", cfg, out)], out, resume, lambda: None, report, started=started)[""]
    runfolder.check_saved(out, config_path, resume)
    with files.folder_lock(out):  # one writer per folder, for the whole run
        extend = runfolder.check_resume(out, config_path, resume, lambda: config_lib.load(config_path), cfg)
        return _run_arms([runfolder.Arm("", cfg, out)], out, resume, lambda: None, report, extend, started=started)[""]


@cluster_lib.shared  # a study's evolution: every process of a led `reproduce` runs it (mjx_fable.cluster)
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
    sweep_path = out / runfolder.SWEEP_FILE
    if not cluster_lib.current().writer:  # a cluster's other processes never touch the folder
        arms = [runfolder.Arm(name, cfg, out / name) for name, cfg in sweep.arms]
        return _run_arms(arms, out, resume, lambda: None, progress, False, one_scan, started)
    runfolder.check_saved(out, sweep_path, resume, in_study)
    with files.folder_lock(out):  # one writer per folder (the arms' folders are inside it), for the whole run
        extend = runfolder.check_resume(out, sweep_path, resume, lambda: config_lib.load_sweep(sweep_path), sweep)
        arms = [runfolder.Arm(name, cfg, out / name) for name, cfg in sweep.arms]
        return _run_arms(arms, out, resume, lambda: files.atomic_write(sweep_path, config_lib.dump_sweep(sweep)),
                         progress, extend, one_scan, started)
