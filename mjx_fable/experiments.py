"""Experiments on evolved genomes: evaluate a saved genome on a grid of robot variants.

The grid is robots (hip damping, encoder noise) x ground frictions x repeats, evaluated in one jitted,
vmapped call; repeats differ only in their encoder-noise draws.

Precision. In float32 (the default, as in evolution) a rollout's result depends on the batch it was
evaluated in: XLA lays out and fuses a batch of 12 differently from a batch of 1, the rounding differs,
and the walking robot is chaotic, so one genome measured 0.3252 m alone and 0.3035 m inside a batch of 12
(6 s). Repeats are therefore reported as statistics, never as one number. `x64=True` evaluates in
float64, where the batch shape changes results only at ~1e-9 (tested): use it for exact comparisons.
A saved best genome re-evaluates to its logged distance bit for bit only with the evolution's own key,
dtype and batch shape (tests/test_evolve.py).
"""


import dataclasses
import functools
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.experimental
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from mujoco import mjx

from mjx_fable import config as config_lib

from mjx_fable import study_config
from mjx_fable import cluster, files, genome, memory, physics, robot, rollout
from mjx_fable import problem as problem_lib


def _enable_x64(on: bool):
    """jax.enable_x64 (a context manager since jax 0.4.x), or its older home in jax.experimental."""
    fn = getattr(jax, "enable_x64", None)
    if fn is None:  # pragma: no cover - older/newer jax layouts
        fn = jax.experimental.enable_x64
    return fn(on)


def load_genome(path: str | Path, gspec: genome.GenomeSpec, run: int | None = None) -> tuple[np.ndarray, dict]:
    """Read best_genome.json -> (physical vector in gspec order, the run's record)."""
    path = Path(path)
    try:
        runs = files.read_json(path, "genome file", keys=("runs",))["runs"]
    except files.FileError as e:
        raise config_lib.ConfigError(str(e)) from None
    if not isinstance(runs, list) or not runs or not all(isinstance(r, dict) and isinstance(r.get("params"), dict) for r in runs):
        raise config_lib.ConfigError(f"genome file {path}: holds no runs with params (not a best_genome.json)")
    if run is None:
        run = int(np.argmax([r.get("distance_m") or 0.0 for r in runs]))
    if not 0 <= run < len(runs):
        raise config_lib.ConfigError(f"genome file {path}: run {run} not in [0, {len(runs)})")
    try:
        x = genome.from_dict(gspec, runs[run]["params"])
    except ValueError as e:
        raise config_lib.ConfigError(f"genome file {path}: {e}") from None
    return x, runs[run]


def evaluate_genome(
    cfg: config_lib.ExperimentConfig,
    genome_path: str | Path,
    damping: list[float],
    noise: list[float],
    friction: list[float],
    repeats: int = 1,
    run: int | None = None,
    seed: int = 0,
    x64: bool = False,
) -> dict:
    """Evaluate one saved genome on robots x frictions x repeats; returns a JSON-able summary.

    x64: evaluate in float64 (results independent of the batch shape; see the module docstring).
    """
    if repeats < 1:
        raise config_lib.ConfigError(f"--repeats: must be >= 1, got {repeats}")
    vcfg = config_lib.VariantsConfig(hip_damping=tuple(damping), noise_level=tuple(noise), friction=tuple(friction))
    try:
        robot.check_cone_friction(cfg.robot.cone, vcfg.friction, "--friction")
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    x, record = load_genome(genome_path, gspec, run)
    (hip_damping, noise_level, friction0), metrics = evaluate_physical(cfg, np.asarray(x), vcfg, repeats, seed, x64)
    n_base = hip_damping.shape[0]
    rows = []
    for i in range(n_base):
        rows.append(
            {
                "hip_damping": float(hip_damping[i]),
                "noise_level": float(noise_level[i]),
                "friction": float(friction0[i]),
                "distance_mean": float(np.mean(metrics.distance[:, i])),
                "distance_std": float(np.std(metrics.distance[:, i])),
                "distance_min": float(np.min(metrics.distance[:, i])),
                "distance_max": float(np.max(metrics.distance[:, i])),
                "forward_mean": float(np.mean(metrics.forward[:, i])),
                "forward_std": float(np.std(metrics.forward[:, i])),
                "rmse_mean": float(np.mean(metrics.rmse[:, i])),
                "rmse_std": float(np.std(metrics.rmse[:, i])),
                "fallen": int(np.sum(metrics.fallen[:, i])),
                "invalid": int(np.sum(metrics.invalid[:, i])),
                "distance": metrics.distance[:, i].tolist(),
            }
        )
    return {
        "genome": str(genome_path),
        "run": record.get("run"),
        "params": record["params"],
        "config": config_lib.to_dict(cfg),
        "repeats": repeats,
        "dtype": "float64" if x64 else "float32",
        "rows": rows,
    }


@cluster.shared
def evaluate_physical(cfg: config_lib.ExperimentConfig, x: np.ndarray, vcfg: config_lib.VariantsConfig, repeats: int,
                      seed: int, x64: bool) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], rollout.Metrics]:
    """One genome's physical parameters `x` on the grid of `vcfg` (robots paired with their noise, times
    frictions) x `repeats`, in one call (over a cluster: each process its share): ((hip_damping,
    noise_level, first friction) per grid cell, numpy Metrics with leading shape (repeats, cells)).
    Rollout b (repeat-major) draws its encoder noise from split(key(seed), repeats * cells)[b]."""
    with _enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
        one = problem_lib.physical_to_params(cfg, gspec, jnp.asarray(x, dtype))
        n_grid = len(vcfg.hip_damping) * len(vcfg.friction)
        n = repeats * n_grid
        m, spec = problem_lib.rollout_spec(cfg, n, trace=False)  # one call: every rollout at once
        memory.check("--repeats", f"{repeats:,} repeats x {n_grid} robots x frictions in one call", n,
                     memory.rollout_bytes(spec), physics.on_host(spec.backend),
                     "--repeats (or the robots and frictions: --damping, --noise, --friction)",
                     parts=memory.rollout_parts(spec))
        base = robot.grid(vcfg.hip_damping, vcfg.noise_level, vcfg.friction)
        n_base = base.hip_damping.shape[0]  # = n_grid (robots paired with their noise, times frictions)
        variants = jax.tree.map(lambda a: jnp.concatenate([a] * repeats), base)  # repeat-major
        params = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)), one)
        keys = jax.random.split(jax.random.key(seed), n)
        metrics, _, _ = evaluate_rollouts(spec, physics.put_model(m), variants, params, keys, max_batch=n)
    metrics = jax.tree.map(lambda a: np.asarray(a).reshape((repeats, n_base) + a.shape[1:]), metrics)
    cells = (np.asarray(base.hip_damping), np.asarray(base.noise_level), np.asarray(base.friction_values[:, 0]))
    return cells, metrics


# ---------------------------------------------------------------------------------------------
# The paper's tests after the evolutions (Sect. 3): every one is a flat batch of rollouts
# (controllers x robots x grounds x repetitions), evaluated by one jitted, vmapped program in chunks.


class Controller(NamedTuple):
    """A tested controller: an evolved genome run with the cerebellum. label: e.g. "adapt_in_evo" (or
    "adapt_in_evo/run1" with several runs); arm and run: where it was evolved; cfg: that arm's config
    (genome layout, fixed PID, CPG constants); x: its physical genome (float32 values as scored)."""

    label: str
    arm: str
    run: int
    cfg: config_lib.ExperimentConfig
    x: np.ndarray


class TestRun(NamedTuple):
    """A test's rollouts: `table` (a dict of equal-length columns, one row per rollout), `traces` (each
    Trace field as an array with that leading axis, or None without a trace) and `physics` (the engines
    that stepped it, as `for_call` chose them: what a study stage records)."""

    table: dict
    traces: dict | None
    physics: list


TABLE_METRICS = ("distance", "forward", "rmse", "rmse_window", "mean_abs_torque", "max_abs_u_pl", "min_up")


def controller_params(c: Controller) -> rollout.Params:
    gspec = genome.genome_spec(evolve_pid=c.cfg.evolve.evolve_pid)
    x = np.asarray(c.x, np.float64)
    if x.shape != (gspec.size,):
        raise config_lib.ConfigError(f"controller {c.label}: genome has shape {x.shape}, its arm needs ({gspec.size},)")
    return problem_lib.physical_to_params(c.cfg, gspec, jnp.asarray(x, jnp.result_type(float)))


def _test_config(controllers: list[Controller], duration: float, window: tuple[float, float],
                 trace_every: int, controller: str = "pid+cerebellum") -> config_lib.ExperimentConfig:
    """The rollout settings of a test: the controllers' robot and cerebellum (they must agree), the
    `controller` (the cerebellum on, as in every test of the paper), the test's horizon, distance window
    and trace."""
    first = controllers[0].cfg
    for c in controllers[1:]:
        for section in ("robot", "cerebellum"):
            if getattr(c.cfg, section) != getattr(first, section):
                raise config_lib.ConfigError(
                    f"controllers {controllers[0].label} and {c.label}: their arms' {section} sections differ; "
                    "a test runs every controller on the same robot and cerebellum"
                )
    r = dataclasses.replace(
        first.rollout, duration=float(duration), window_start=float(window[0]), window_end=float(window[1]),
        controller=controller, trace_every=int(trace_every), rmse_window_start=None,
    )
    return dataclasses.replace(first, rollout=r)


def _available_bytes() -> int:
    return memory.available_bytes()


def auto_batch(spec: rollout.RolloutSpec, n: int, fraction: float = 0.5) -> int:
    """Rollouts per call that fit in `fraction` of the free memory of the default device (at most n):
    each needs memory.rollout_bytes (MEMORY_PER_CARRY times its scan carry plus its trace)."""
    return int(max(1, min(n, fraction * _available_bytes() // memory.rollout_bytes(spec))))


# Host bytes a test keeps per rollout besides its trace: its inputs (robot variant, controller params,
# key, indices), its metrics (per chunk and joined) and its table row; an upper bound (tests/test_memory.py).
HOST_BYTES_PER_ROLLOUT = 2048


def check_test_size(test: str, n: int, duration: float, trace_every: int, robot_cfg: robot.RobotConfig, x64: bool,
                    keys: tuple[str, ...]) -> None:
    """ConfigError naming keys[0] (and the other keys to lower) unless the host memory holds a test of `n`
    rollouts: inputs, metrics, table and traces (kept per chunk and joined), before anything is built."""
    records = robot_cfg.steps(duration) // trace_every if trace_every else 0
    per = HOST_BYTES_PER_ROLLOUT + 3 * memory.trace_bytes(records, 8 if x64 else 4)
    memory.check(keys[0], f"the {test} test", n, per, True, " or ".join(keys))


def study_test_sizes(study: study_config.StudyConfig, n_controllers: int) -> dict[str, tuple[int, float, tuple[str, ...]]]:
    """Per test after the selection (STUDY_TESTS): (rollouts, horizon s, keys that set its size)."""
    return {name: test.size(study, n_controllers) for name, test in STUDY_TESTS.items()}


def _select_size(cfg: config_lib.ExperimentConfig, study: study_config.StudyConfig, n_candidates: int,
                 repeats: int | None = None) -> tuple[int, int]:
    """(rollouts, trace_every) of a selection of `n_candidates` on `cfg`'s variants, `repeats` draws each
    (None: study.select_repeats)."""
    steps = cfg.robot.steps(cfg.rollout.duration)
    trace_every = study.trace_every if study.trace_every and steps % study.trace_every == 0 else 0
    repeats = study.select_repeats if repeats is None else repeats
    return n_candidates * cfg.variants.n_robots * len(cfg.variants.friction) * repeats, trace_every


def check_study_sizes(study: study_config.Study, x64: bool = False) -> None:
    """Every test of `mjx-fable reproduce` checked against the host memory (check_test_size) before the
    study starts, so that a grid too large for the machine is refused now, not after the evolutions."""
    st = study.study
    after = study.sweep.arm("adapt_after_evo")
    n_runs = after.evolve.n_runs
    rc = after.robot
    arms = 2 if st.selection == "repeats" else 1  # both arms' candidates, or adapt-after-evo's alone
    n, trace_every = _select_size(after, st, n_runs * st.select_top)
    check_test_size("selection", arms * n, after.rollout.duration, trace_every, rc, x64,
                    ("study.select_top", "study.select_repeats"))
    for test, (n, duration, keys) in study_test_sizes(st, 2 * n_runs).items():
        check_test_size(test, n, duration, st.trace_every, rc, x64, keys)


def _check_study_test(test: str, controllers: list, study: study_config.StudyConfig, x64: bool) -> None:
    n, duration, keys = study_test_sizes(study, len(controllers))[test]
    check_test_size(test, n, duration, study.trace_every, controllers[0].cfg.robot, x64, keys)


def _flat_evaluator(spec: rollout.RolloutSpec, cache_key):
    """The jitted flat evaluator of `spec` (a spec resolved to one engine by the caller), or, with a
    `cache_key` ((robot, rollout and cerebellum configs, x64), engine name), the one of that setting,
    built once per process (`_setting_evaluator`), so that tests sharing a setting and chunk shape (e.g.
    the selection, base and grid of a small study) trace and compile once."""
    if cache_key is None:
        return rollout.make_evaluate_flat(spec)
    setting, backend = cache_key
    return _setting_evaluator(*setting, backend)


@functools.cache
def _setting_evaluator(robot_cfg, rollout_cfg, cerebellum_cfg, x64: bool, backend: str):
    """The jitted flat evaluator of one test setting on one engine; its spec is built from the setting
    itself, so the key determines it (the model of `robot_cfg`, in float64 if x64, with its initial state
    on the device the engine runs on, as `rollout.for_call` places it)."""
    with _enable_x64(x64):
        spec = rollout.make_spec(robot_cfg, rollout_cfg, robot.load_model(robot_cfg), cerebellum_cfg)
    spec = dataclasses.replace(spec, backend=backend, data0=physics.to_device(backend, spec.data0))
    return rollout.make_evaluate_flat(spec)


def batch_shardings():
    """(split, replicated): NamedShardings over a 1-D mesh of this process's devices (`jax.local_devices()`,
    all of them in a run of one process) that split a leading batch axis, or replicate."""
    mesh = Mesh(np.asarray(jax.local_devices()), ("batch",))
    return NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())


class Rollouts(NamedTuple):
    """What `evaluate_rollouts` returns: numpy metrics and trace with leading axis B, and the physics
    engine that stepped them (physics.choose per chunk), for the caller's record."""

    metrics: rollout.Metrics
    trace: rollout.Trace | None
    physics: str


def evaluate_rollouts(spec: rollout.RolloutSpec, model: mjx.Model, variants: robot.Variant,
                      params: rollout.Params, keys: jax.Array, max_batch: int = 0,
                      progress: Callable[[int, int], None] | None = None, cache_key=None,
                      shard: bool = False) -> Rollouts:
    """Run B rollouts (leading axis B of variants, params, keys) in chunks of `max_batch` (0: auto_batch)
    of one jitted program; the last chunk is padded with copies of its last rollout, so every call has
    the same shape and compiles once. Returns `Rollouts` (numpy Metrics, Trace | None with leading
    axis B, and the engine's name).

    shard: each chunk is split over all of this process's devices (`jax.local_devices()`; the chunk then
    is max_batch or auto_batch per device, rounded to a multiple of the device count); the program is the
    same, XLA partitions it.

    Over a cluster of processes (mjx_fable.cluster; every process calls this with the same arguments),
    each process evaluates its contiguous share of the B rollouts as above, and gets every share back
    (`Cluster.gather`): a rollout keeps its variant, params and key, so the results are those of one
    process, up to the float32 batch effect below.

    In float64 the results do not depend on the chunking (tested at 1e-8); in float32 a walking robot's
    rollout depends on the batch it is computed in at the rounding level, amplified by the chaos of
    contacts (module docstring), so a different chunk size gives statistically equal, not equal, results.
    """
    cl = cluster.current()
    if cl.active:  # each process its contiguous share (padded to equal shapes), then every share on every process
        n = int(keys.shape[0])
        lo, size = cl.process_id * cl.chunk(n), cl.chunk(n)
        report = None if progress is None else (lambda done, _: progress(min(n, round(done / size * n)), n))
        local = _evaluate_local(spec, model, *_padded_rows((variants, params, keys), lo, size, n), max_batch, report,
                                cache_key, shard)
        metrics, trace = cl.gather((local.metrics, local.trace), n, "the rollouts' results")
        return Rollouts(metrics, trace, local.physics)
    return _evaluate_local(spec, model, variants, params, keys, max_batch, progress, cache_key, shard)


def _padded_rows(tree, lo: int, size: int, n: int):
    """Rows lo .. lo + size - 1 of every leaf (leading axis n), the ones past the end copies of row n - 1:
    every call then has the same shape."""
    idx = np.minimum(np.arange(lo, lo + size), n - 1)
    return jax.tree.map(lambda a: a[idx], tree)


def _evaluate_local(spec, model, variants, params, keys, max_batch, progress, cache_key, shard) -> Rollouts:
    """evaluate_rollouts in this process, on its own devices."""
    n = int(keys.shape[0])
    n_dev = jax.local_device_count() if shard else 1
    chunk = int(max_batch) if max_batch else auto_batch(spec, -(-n // n_dev))
    chunk = max(1, min(chunk, -(-n // n_dev))) * n_dev  # per device, times the devices
    _check_chunk(spec if shard else rollout.for_call(spec, chunk), chunk // n_dev, max_batch)
    if shard:
        spec = problem_lib.sharded_backend(spec, "study.shard")
    else:  # auto: per chunk (physics.choose); native on a GPU machine runs on the host
        spec = rollout.for_call(spec, chunk)
        # Copied to the host once (a no-op elsewhere), not chunk by chunk.
        model, variants, params, keys = physics.to_device(spec.backend, (model, variants, params, keys))
    fn = _flat_evaluator(spec, None if cache_key is None else (cache_key, spec.backend))
    if shard:
        split, replicated = batch_shardings()
        model = jax.device_put(model, replicated)
    outs = []
    for start in range(0, n, chunk):
        args = _padded_rows((variants, params, keys), start, chunk, n)
        if shard:
            args = jax.device_put(args, split)
        with physics.device(spec.backend):
            m, tr = fn(model, *args)
        outs.append(jax.device_get((m, tr)))
        if progress is not None:
            progress(min(start + chunk, n), n)
    cat = lambda *xs: np.concatenate(xs)[:n]  # noqa: E731
    metrics = jax.tree.map(cat, *[o[0] for o in outs])
    trace = None if outs[0][1] is None else jax.tree.map(cat, *[o[1] for o in outs])
    return Rollouts(metrics, trace, spec.backend)


def _check_chunk(spec: rollout.RolloutSpec, per_device: int, max_batch: int) -> None:
    """ConfigError unless a chunk of `per_device` rollouts fits the free memory of the device it runs on."""
    on_host = physics.on_host(spec.backend)
    lower = ("study.max_batch (0: the largest chunk that fits)" if max_batch else
             "the test's duration or study.trace_every (one rollout does not fit)")
    memory.check("study.max_batch", f"a chunk of {per_device:,} rollouts per call", per_device,
                 memory.rollout_bytes(spec), on_host, lower, parts=memory.rollout_parts(spec))


def robot_population(n: int, seed: int, damping_range=robot.PERTURBED_DAMPING,
                     noise_range=robot.PERTURBED_NOISE) -> tuple[np.ndarray, np.ndarray]:
    """The paper's perturbed robots, reproducible from `seed`: (hip_damping (n,), noise_level (n,)), float64."""
    d, z = robot.random_robots(jax.random.key(seed), n, tuple(damping_range), tuple(noise_range))
    return np.asarray(d, np.float64), np.asarray(z, np.float64)


@cluster.shared
def run_test(controllers: list[Controller], damping, noise, schedules: list[tuple[tuple[float, float], ...]],
             ground_labels: list, repeats: int, duration: float, window: tuple[float, float], seed: int,
             trace_every: int = 0, max_batch: int = 0, x64: bool = False,
             progress: Callable[[int, int], None] | None = None, shard: bool = False,
             controller: str = "pid+cerebellum") -> TestRun:
    """Every controller on every robot x ground x repetition, with the cerebellum (`controller`: the
    rollout controller every genome runs with), as one batch.

    Robots are (damping[r], noise[r]); a ground is a friction schedule ((0, mu0), (t1, mu1), ...), all
    with the same number of segments. Repetition n of robot r on ground f draws the same encoder noise
    for every controller (paired comparisons), from key fold_in(key(seed), (r * F + f) * N + n).
    Returns a TestRun: the table is a dict of equal-length columns, one row per rollout (controller, arm,
    run, robot, ground, repeat, hip_damping, noise_level, friction, the metrics of TABLE_METRICS, share_*,
    n_rfs_max, overflow, fallen, invalid), ordered controller, robot, ground, repeat; traces
    (trace_every > 0) maps each Trace field to an array with that leading axis; physics names the engine.
    """
    damping = np.asarray(damping, np.float64).reshape(-1)
    noise = np.asarray(noise, np.float64).reshape(-1)
    if damping.shape != noise.shape or damping.size == 0:
        raise config_lib.ConfigError(f"robots: damping {damping.shape} and noise {noise.shape} must be equal, non-empty")
    if len(schedules) != len(ground_labels) or not schedules:
        raise config_lib.ConfigError("grounds: need one label per friction schedule, and at least one")
    if not controllers:
        raise config_lib.ConfigError("a test needs at least one controller")
    n_c, n_r, n_f, n_n = len(controllers), damping.size, len(schedules), int(repeats)
    cfg = _test_config(controllers, duration, window, trace_every, controller)
    for sched in schedules:
        try:
            robot.check_cone_friction(cfg.robot.cone, [mu for _, mu in sched], "friction")
        except ValueError as e:
            raise config_lib.ConfigError(str(e)) from None
    with _enable_x64(x64):
        m, spec = problem_lib.rollout_spec(cfg)  # resolved per chunk (evaluate_rollouts)
        one = [[robot.make_variant(float(damping[r]), float(noise[r]), sched) for sched in schedules] for r in range(n_r)]
        base = robot.stack_variants([v for row in one for v in row])  # (R * F,), robot-major
        base_keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(jnp.arange(n_r * n_f * n_n))
        params = jax.tree.map(lambda *xs: jnp.stack(xs), *[controller_params(c) for c in controllers])  # (C,)
        # Flat index b = ((c * R + r) * F + f) * N + n.
        b = np.arange(n_c * n_r * n_f * n_n)
        c_i, rfn = b // (n_r * n_f * n_n), b % (n_r * n_f * n_n)
        rf_i = rfn // n_n
        variants = jax.tree.map(lambda a: a[rf_i], base)
        flat_params = jax.tree.map(lambda a: a[c_i], params)
        metrics, trace, engine = evaluate_rollouts(
            spec, physics.put_model(m), variants, flat_params, base_keys[rfn], max_batch, progress,
            cache_key=(cfg.robot, cfg.rollout, cfg.cerebellum, x64), shard=shard)
    r_i, f_i, n_i = rf_i // n_f, rf_i % n_f, rfn % n_n
    table = {
        "controller": np.asarray([controllers[i].label for i in c_i]),
        "arm": np.asarray([controllers[i].arm for i in c_i]),
        "run": np.asarray([controllers[i].run for i in c_i]),
        "robot": r_i,
        "ground": np.asarray([ground_labels[i] for i in f_i]),
        "repeat": n_i,
        "hip_damping": damping[r_i],
        "noise_level": noise[r_i],
        # The coefficient of a constant ground; a schedule as t:mu,... (render's --friction syntax).
        "friction": (np.asarray([schedules[i][0][1] for i in f_i], np.float64) if all(len(s) == 1 for s in schedules)
                     else np.asarray([schedule_text(schedules[i]) for i in f_i])),
    }
    for name in TABLE_METRICS:
        table[name] = np.asarray(getattr(metrics, name), np.float64)
    for j, part in enumerate(("fb", "lwpr", "pl")):
        table[f"share_{part}"] = np.asarray(metrics.share[:, j], np.float64)
        table[f"share_window_{part}"] = np.asarray(metrics.share_window[:, j], np.float64)
    table["n_rfs_max"] = np.max(metrics.n_rfs_max, axis=1)
    table["overflow"] = np.sum(metrics.n_overflow, axis=1)
    table["fallen"] = np.asarray(metrics.fallen)
    table["invalid"] = np.asarray(metrics.invalid)
    traces = None if trace is None else {k: np.asarray(v) for k, v in trace._asdict().items()}
    return TestRun(table, traces, [engine])


def schedule_text(schedule) -> str:
    """((0, 1.0), (50, 0.0), (100, 0.5)) -> "0:1,50:0,100:0.5" (`--friction`'s syntax)."""
    return ",".join(f"{float(t):g}:{float(mu):g}" for t, mu in schedule)


def _rows(table: dict, mask: np.ndarray) -> dict:
    return {k: v[mask] for k, v in table.items()}


SELECTIONS = study_config.SELECTIONS


def selection_robots(cfg: config_lib.ExperimentConfig, noise_floor: float = 0.0) -> tuple[list[float], list[float]]:
    """The robots a selection re-evaluates on: the evolution's own (`cfg.variants`), each with at least
    `noise_floor` encoder noise, so that repeated evaluations are draws (a noise-free robot's would be
    copies of one deterministic rollout)."""
    damping, noise = cfg.variants.robots()
    return list(damping), [max(float(n), float(noise_floor)) for n in noise]


def reevaluate(candidates: list[Controller], study: study_config.StudyConfig, repeats: int, noise_floor: float,
               controller: str = "pid+cerebellum", x64: bool = False, max_batch: int = 0,
               progress: Callable[[int, int], None] | None = None, seed_offset: int = 0) -> TestRun:
    """Every candidate (genomes of one arm) on its evolution's robots and frictions (`selection_robots`)
    and horizon, `repeats` encoder-noise draws each, distance over the whole run (the fitness's window),
    with `controller`. All candidates go in one batch, and candidate i meets the same draws as every other
    (paired). Returns run_test's TestRun, its table with a `candidate` column = index into `candidates`."""
    cfg = candidates[0].cfg
    v = cfg.variants
    schedules = [((0.0, float(mu)),) for mu in v.friction]
    labelled = [c._replace(label=f"{c.label}#{i}") for i, c in enumerate(candidates)]
    # The study's trace setting when it fits the horizon (the trace is dropped; a test of the same horizon
    # then reuses this program), else none.
    n, trace_every = _select_size(cfg, study, len(candidates), repeats)
    check_test_size("selection", n, cfg.rollout.duration, trace_every, cfg.robot, x64,
                    ("study.select_top", "study.select_repeats"))
    damping, noise = selection_robots(cfg, noise_floor)
    table, _, engines = run_test(labelled, damping, noise, schedules, list(v.friction), repeats,
                                 cfg.rollout.duration, (0.0, cfg.rollout.duration), study.seed + seed_offset,
                                 trace_every, max_batch, x64, progress, shard=study.shard, controller=controller)
    table["candidate"] = np.asarray([int(lbl.rsplit("#", 1)[1]) for lbl in table["controller"]])
    return TestRun(table, None, engines)


def candidate_scores(table: dict[str, np.ndarray], n_candidates: int, fall_mode: str = "ignore") -> list[dict]:
    """Per candidate of a `reevaluate` table: its mean and std of the distance (`distance_until_fall` under
    evolve.fitness_fall = until_fall, as its fitness counted it), the rollouts, the falls and the invalid
    ones."""
    column = "distance_until_fall" if fall_mode == "until_fall" and "distance_until_fall" in table else "distance"
    out = []
    for i in range(n_candidates):
        mine = table["candidate"] == i
        d = np.asarray(table[column][mine], np.float64)
        out.append({"mean": float(np.mean(d)), "std": float(np.std(d)), "rollouts": int(np.sum(mine)),
                    "fallen": int(np.sum(table["fallen"][mine])), "invalid": int(np.sum(table["invalid"][mine]))})
    return out


def rank_key(score: dict) -> tuple:
    """A candidate's rank (larger is better): any invalid (NaN or exploded) rollout ranks it below every
    valid candidate; among valid ones, fewer falls rank higher (a candidate whose robot flipped in any of
    its rollouts ranks below every one that never flipped); the mean distance decides within equal falls."""
    return (score["invalid"] == 0, -score["fallen"], score["mean"])


def choose_winners(candidates: list[Controller], scores: list[dict]) -> dict[int, int]:
    """{run: index of its best candidate by `rank_key`}."""
    best = {}
    for run in sorted({c.run for c in candidates}):
        mine = [i for i, c in enumerate(candidates) if c.run == run]
        best[run] = max(mine, key=lambda i: rank_key(scores[i]))
    return best


def select_after_evo(candidates: list[Controller], study: study_config.StudyConfig, x64: bool = False,
                     max_batch: int = 0, progress: Callable[[int, int], None] | None = None
                     ) -> tuple[dict[str, np.ndarray], dict[int, int]]:
    """The paper's adapt-after-evo selection (Sect. 3, study.selection = "paper"): the cerebellum plugged
    into the best evolved individuals of each run, each re-evaluated study.select_repeats times on its
    evolution's own robots and horizon (score = mean distance over the whole run, the fitness), ranked
    fall-aware (`rank_key`). All candidates of all runs go in one batch. Returns (table with a `candidate`
    column = index into `candidates`, {run: index of its best})."""
    table = reevaluate(candidates, study, study.select_repeats, 0.0, x64=x64, max_batch=max_batch,
                       progress=progress).table
    return table, choose_winners(candidates, candidate_scores(table, len(candidates)))


def base_comparison(controllers: list[Controller], study: study_config.StudyConfig, x64: bool = False,
                    progress: Callable[[int, int], None] | None = None):
    """Each winner with the cerebellum on the nominal robot (damping 0.15, noise study.base_noise,
    friction 1), study.base_repeats times, distance in study.base_window. progress(done, total) after
    each chunk of rollouts, as for every test."""
    _check_study_test("base", controllers, study, x64)
    return run_test(controllers, [robot.NOMINAL_DAMPING], [study.base_noise], [((0.0, 1.0),)], [1.0],
                    study.base_repeats, study.base_duration, study.base_window, study.seed + 1,
                    study.trace_every, study.max_batch, x64, progress, shard=study.shard)


def robustness_grid(controllers: list[Controller], study: study_config.StudyConfig, x64: bool = False,
                    progress: Callable[[int, int], None] | None = None):
    """The 15 perturbed robots (drawn from study.grid_seed) x study.grid_frictions x repetitions."""
    _check_study_test("grid", controllers, study, x64)  # before the robots are drawn
    damping, noise = robot_population(study.grid_robots, study.grid_seed, study.grid_damping, study.grid_noise)
    schedules = [((0.0, float(mu)),) for mu in study.grid_frictions]
    return run_test(controllers, damping, noise, schedules, [float(mu) for mu in study.grid_frictions],
                    study.grid_repeats, study.grid_duration, study.grid_window, study.seed + 2,
                    study.trace_every, study.max_batch, x64, progress, shard=study.shard)


def dynamic_friction(controllers: list[Controller], study: study_config.StudyConfig, x64: bool = False,
                     progress: Callable[[int, int], None] | None = None):
    """The representative robot under the friction schedule (paper: 1 -> 0 at 50 s -> 0.5 at 100 s)."""
    _check_study_test("dynamic", controllers, study, x64)
    sched = tuple((float(t), float(mu)) for t, mu in study.dynamic_schedule)
    label = " -> ".join(f"{mu:g}" for _, mu in sched)
    return run_test(controllers, [study.dynamic_damping], [study.dynamic_noise], [sched], [label],
                    study.dynamic_repeats, study.dynamic_duration, study.dynamic_window, study.seed + 3,
                    study.trace_every, study.max_batch, x64, progress, shard=study.shard)



class StudyTest(NamedTuple):
    """One of the study's tests after the selection: `run(controllers, study, x64, progress) -> TestRun`
    and `size(study, n_controllers) -> (rollouts, horizon s, the keys that set its size)`."""

    run: Callable
    size: Callable[[study_config.StudyConfig, int], tuple[int, float, tuple[str, ...]]]


# The study's tests, in the order its stages run them: `mjx-fable reproduce` runs a stage per entry,
# `evaluate --experiment NAME` runs one, the memory checks and compare read their sizes. A new test is a
# function built on run_test, its settings in study_config.StudyConfig, one entry here and its report
# section (study/report.py).
STUDY_TESTS = {
    "base": StudyTest(base_comparison, lambda st, n: (n * st.base_repeats, st.base_duration, ("study.base_repeats",))),
    "dynamic": StudyTest(dynamic_friction,
                         lambda st, n: (n * st.dynamic_repeats, st.dynamic_duration, ("study.dynamic_repeats",))),
    "grid": StudyTest(robustness_grid,
                      lambda st, n: (n * st.grid_robots * len(st.grid_frictions) * st.grid_repeats, st.grid_duration,
                                     ("study.grid_robots", "study.grid_repeats", "study.grid_frictions"))),
}

def representative(table: dict[str, np.ndarray]) -> tuple[int, dict[tuple[str, object], int]]:
    """The rollouts of Figures 7-9: the robot whose per-cell mean distances are closest (least squares) to
    the all-robot cell means over every controller and ground, and for each (controller, ground) its
    repetition closest to that robot's cell mean. Returns (robot, {(controller, ground): table row})."""
    ctrl, ground, rob, dist = table["controller"], table["ground"], table["robot"], table["distance"]
    cells = sorted({(c, g) for c, g in zip(ctrl.tolist(), ground.tolist())}, key=str)
    robots = np.unique(rob)
    cost = np.zeros(robots.size)
    for c, g in cells:
        in_cell = (ctrl == c) & (ground == g)
        means = np.array([np.mean(dist[in_cell & (rob == r)]) for r in robots])
        cost += (means - np.mean(means)) ** 2
    best = int(robots[np.argmin(cost)])
    rows = {}
    for c, g in cells:
        idx = np.nonzero((ctrl == c) & (ground == g) & (rob == best))[0]
        rows[(c, g)] = int(idx[np.argmin(np.abs(dist[idx] - np.mean(dist[idx])))])
    return best, rows
