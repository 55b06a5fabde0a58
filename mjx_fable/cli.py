"""Command line: `mjx-fable evolve | evaluate | reproduce | render | bench | compare`.

Every command runs with no arguments on the embedded default config (the paper's adapt-after-evo
protocol); `--config FILE` and `section.key=value` overrides change it. Errors in the input (config
keys, bounds, files) are printed as one line naming the problem, with exit status 2.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from mjx_fable import bench, cache, evolve, experiments, files, genome, render, robot
from mjx_fable import config as config_lib
from mjx_fable.study import compare, reproduce


def _console(stderr: bool = True):
    """A rich Console on stderr (messages, progress) or stdout (tables). Outside a terminal (piped, in a
    file) it neither wraps nor truncates: tables at their full width, one line per message and progress
    event (rich would cut both at 80 columns there)."""
    console = Console(stderr=stderr)
    return console if console.is_terminal else Console(stderr=stderr, width=100_000, soft_wrap=True)


def _progress(console):
    """A progress display for work whose size may be unknown at first: spinner, description, bar, done/total
    and elapsed time (in a terminal; elsewhere its last state is printed once, when it ends)."""
    return Progress(SpinnerColumn(), TextColumn("[progress.description]{task.description}"), BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(), console=console)


def _wrote(console, *paths) -> None:
    """The closing "wrote PATH" lines of a command, one per file or folder that exists."""
    for path in paths:
        path = Path(path)
        if path.exists():
            console.print(f"wrote {path}{'/' if path.is_dir() else ''}", highlight=False)


def _load_cfg(args) -> config_lib.ExperimentConfig:
    return config_lib.load(args.config, args.overrides)


def _describe(cfg: config_lib.ExperimentConfig) -> str:
    e = cfg.evolve
    return (
        f"{e.population} individuals x {cfg.variants.n_robots * len(cfg.variants.friction)} variants"
        f"{f' x {e.fitness_draws} noise draws' if e.fitness_draws > 1 else ''} x {cfg.rollout.duration:g} s ({e.n_runs} run{'s' if e.n_runs > 1 else ''}, {e.strategy})"
    )


def cmd_evolve(args) -> int:
    base = args.config
    if args.resume:
        if args.out is None:
            raise config_lib.ConfigError("--resume needs --out DIR (the folder of the run to continue)")
        if base is None:
            for saved in (Path(args.out) / evolve.SWEEP_FILE, Path(args.out) / "config.yaml"):
                if saved.is_file():
                    base = saved
                    break
    sweep = config_lib.load_sweep(base, args.overrides) if config_lib.is_sweep(base) else None
    cfg = sweep.arms[0][1] if sweep else config_lib.load(base, args.overrides)
    name = sweep.name if sweep else cfg.name
    out = Path(args.out) if args.out else Path("runs") / f"{name}_{time.strftime('%Y%m%d-%H%M%S')}"
    console = _console()
    generations = cfg.evolve.generations
    if sweep:
        console.print(f"[bold]mjx-fable evolve[/] sweep {name}: {generations} generations, {len(sweep.arms)} arms -> {out}")
        for arm, c in sweep.arms:
            console.print(f"  {arm}: {_describe(c)}")
    else:
        console.print(f"[bold]mjx-fable evolve[/] {name}: {generations} generations x {_describe(cfg)} -> {out}")
    with Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    ) as bar:
        task = bar.add_task("generations (first one compiles)", total=generations)

        def progress(done, total, rows):
            bar.update(task, completed=done, description="generations")
            for arm, row in (rows.items() if sweep else [("", rows)]):
                bar.console.print((f"{arm:>16s}  " if arm else "") + format_generation(row))

        if sweep:
            results = evolve.run_sweep(sweep, out, resume=args.resume, progress=progress)
        else:
            results = {"": evolve.run(cfg, out, resume=args.resume, progress=progress)}
    wall = next(iter(results.values())).wall_s
    console.print(f"done in {wall:.1f} s")
    _console(stderr=False).print(evolve_summary(results))
    if sweep and len(results) > 1:
        _console(stderr=False).print(sweep_comparison(results))
    for result in results.values():
        _wrote(console, *(result.out / f for f in ("config.yaml", "generations.jsonl", evolve.INDIVIDUALS_FILE,
                                                   "best_genome.json", f"{evolve.FITNESS_FIGURE}.png",
                                                   f"{evolve.FITNESS_FIGURE}.csv")))
    _wrote(console, *(out / f for f in ((evolve.SWEEP_FILE,) if sweep else ()) + (evolve.CHECKPOINT_FILE,)))
    return 0


def evolve_summary(results: dict):
    """The end of `mjx-fable evolve`: per arm and run, the best distance and the generation that scored it
    (evolve.Result; one evolution: the arm ""), as a rich Table."""
    table = Table(title="best per run (the fitness: distance walked; generation counted from 0)")
    if any(results):
        table.add_column("arm")
    for col in ("run", "best distance m", "generation", "rmse rad"):
        table.add_column(col, justify="right")
    for arm, result in results.items():
        for r, (rec, gen) in enumerate(zip(result.best_genome, result.best_generation or [None] * len(result.best_genome))):
            row = [str(r), _fmt(rec["distance_m"], ".3f"), "–" if gen is None else str(gen), _fmt(rec["rmse_rad"], ".3f")]
            table.add_row(*([arm] if arm else []) + row)
    return table


def sweep_comparison(results: dict):
    """The arms of a sweep side by side: the best, median and worst run's best distance, and the best run."""
    table = Table(title="arms compared (best distance per run)")
    for col, justify in (("arm", "left"), ("runs", "right"), ("best m", "right"), ("median m", "right"),
                         ("worst m", "right"), ("best run", "right"), ("at generation", "right")):
        table.add_column(col, justify=justify)
    for arm, result in results.items():
        d = np.asarray([np.nan if r["distance_m"] is None else r["distance_m"] for r in result.best_genome], np.float64)
        i = int(np.nanargmax(d)) if np.isfinite(d).any() else 0
        gens = result.best_generation or [None] * len(d)
        table.add_row(arm, str(len(d)), _fmt(_finite(np.nanmax(d)), ".3f"), _fmt(_finite(np.nanmedian(d)), ".3f"),
                      _fmt(_finite(np.nanmin(d)), ".3f"), str(i), "–" if gens[i] is None else str(gens[i]))
    return table


def _finite(x):
    return float(x) if np.isfinite(x) else None


def _fmt(value, spec: str) -> str:
    """A logged number for the terminal; the log's null (NaN/inf, strict JSON) prints as nan."""
    return "nan" if value is None else format(value, spec)


def format_generation(row: dict) -> str:
    """One line of `mjx-fable evolve`'s progress for a generations.jsonl row."""
    line = (
        f"gen {row['generation']:3d}  best {_fmt(row['best_distance'], '.3f')} m"
        f"  mean {_fmt(row['mean_distance'], '.3f')} m  best-so-far {_fmt(row['best_so_far'], '.3f')} m"
        f"  rmse {_fmt(row['best_rmse'], '.3f')} rad  std {_fmt(row['std'], '.3f')}"
        f"  invalid {row['invalid']}  {row['wall_s']:.1f} s"
    )
    if row.get("not_told"):
        line += f"  (no valid rollout in {row['not_told']} run(s): strategy not told)"
    return line


def _parse_floats(text: str, name: str) -> list[float]:
    items = text.split(",")
    empty = [i for i, x in enumerate(items) if not x.strip()]
    if empty:
        raise config_lib.ConfigError(f"--{name}: item {empty[0] + 1} of {text!r} is empty")
    try:
        return [float(x) for x in items]
    except ValueError:
        raise config_lib.ConfigError(f"--{name}: expected comma-separated numbers, got {text!r}") from None


def _genome_file(source: Path) -> Path:
    """The best_genome.json a command reads from a run folder or a file; a sweep folder or a reproduce
    folder names the arm folders that hold one."""
    path = source / "best_genome.json" if source.is_dir() else source
    if path.is_file():
        return path
    hint = ""
    for folder in (source, source / "evolution"):
        if source.is_dir() and (folder / "sweep.yaml").is_file():
            arms = sorted(p.name for p in folder.iterdir() if (p / "best_genome.json").is_file())
            hint = f" ({source} is a {'reproduce' if folder != source else 'sweep'} folder; its arms: " + \
                ", ".join(str(folder / a) for a in arms) + ")"
            break
    raise config_lib.ConfigError(f"genome file not found: {path}{hint}")


def cmd_evaluate(args) -> int:
    genome_path = _genome_file(Path(args.genome))
    saved = genome_path.parent / "config.yaml"
    base = args.config if args.config is not None else (saved if saved.is_file() else None)
    if args.experiment is not None:
        return _evaluate_experiment(args, genome_path, base)
    cfg = config_lib.load(base, args.overrides)
    damping = _parse_floats(args.damping, "damping")
    noise = _parse_floats(args.noise, "noise")
    if len(noise) == 1 and len(damping) > 1:
        noise = noise * len(damping)
    friction = _parse_floats(args.friction, "friction")
    if args.json:
        files.check_replaceable(args.json, args.force)
        files.check_writable(Path(args.json).parent)  # before compiling
    console = _console()
    n = args.repeats * len(damping) * len(friction)
    console.print(f"[bold]mjx-fable evaluate[/] {genome_path}: {len(damping)} robot(s) x {len(friction)} friction(s) x "
                  f"{args.repeats} repeat(s) = {n} rollouts x {cfg.rollout.duration:g} s "
                  f"({'float64' if args.x64 else 'float32'}, {cfg.rollout.controller})")
    t0 = time.perf_counter()
    with _progress(console) as bar:
        task = bar.add_task("evaluating in one call (compiled first)", total=None)
        res = experiments.evaluate_genome(
            cfg, genome_path, damping, noise, friction, repeats=args.repeats, run=args.run, seed=args.seed, x64=args.x64
        )
        bar.update(task, total=n, completed=n, description="evaluated")
    console.print(f"evaluated {n} rollouts in {time.perf_counter() - t0:.1f} s")
    table = Table(title=f"{genome_path} ({cfg.rollout.duration:g} s, {args.repeats} repeats, {res['dtype']};"
                        " mean ± std over repeats; forward: signed x displacement)")
    for col in ("damping", "noise", "friction", "distance m", "forward m", "rmse rad", "fallen", "invalid"):
        table.add_column(col, justify="right")
    for row in res["rows"]:
        table.add_row(
            f"{row['hip_damping']:.3f}",
            f"{row['noise_level']:.3f}",
            f"{row['friction']:.2f}",
            f"{row['distance_mean']:.3f} ± {row['distance_std']:.3f}",
            f"{row['forward_mean']:+.3f} ± {row['forward_std']:.3f}",
            f"{row['rmse_mean']:.3f} ± {row['rmse_std']:.3f}",
            str(row["fallen"]),
            str(row["invalid"]),
        )
    _console(stderr=False).print(table)
    if args.json:
        files.write_json(args.json, res)
        _wrote(console, args.json)
    return 0


def _evaluate_experiment(args, genome_path: Path, base) -> int:
    """`mjx-fable evaluate GENOME --experiment base|grid|dynamic`: one of the paper's tests on one saved
    genome, with the cerebellum, at the study's settings (`study.key=value` overrides them)."""
    study_over = [o for o in args.overrides if o.split("=", 1)[0].strip().startswith("study.")]
    cfg = config_lib.load(base, [o for o in args.overrides if o not in study_over])
    data = config_lib.parse_overrides(study_over).get("study", {})
    study = config_lib._build(config_lib.StudyConfig, data, "study")
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    x, record = experiments.load_genome(genome_path, gspec, args.run)
    run = int(record.get("run") or 0)
    # The genome's origin: its arm (a sweep's arm folder) or run folder, and its run, tested with the cerebellum.
    arm = genome_path.parent.name if (genome_path.parent / "config.yaml").is_file() else cfg.name
    ctrl = experiments.Controller(f"{arm}/run{run}", arm, run, cfg, np.asarray(x, np.float32))
    if args.csv:
        files.check_replaceable(args.csv, args.force)
        files.check_writable(Path(args.csv).parent)  # before compiling
    fn = {"base": experiments.base_comparison, "grid": experiments.robustness_grid,
          "dynamic": experiments.dynamic_friction}[args.experiment]
    n, duration, _ = experiments.study_test_sizes(study, 1)[args.experiment]
    console = _console()
    console.print(f"[bold]mjx-fable evaluate[/] {genome_path} (run {run}): the {args.experiment} test with the cerebellum, "
                  f"{n} rollouts x {duration:g} s")
    t0 = time.perf_counter()
    with _progress(console) as bar:
        task = bar.add_task(f"{args.experiment} test (the first chunk compiles)", total=n)

        def progress(done, total):
            bar.update(task, completed=done, total=total, description=f"{args.experiment} test")
            bar.console.print(f"  {done}/{total} rollouts ({time.perf_counter() - t0:.1f} s)")

        table, _ = fn([ctrl], study, args.x64, progress=progress)
    experiments.pop_physics(table)  # the CSV keeps a stage table's columns
    title = (f"{genome_path}: {args.experiment} test with the cerebellum (mean ± std over robots x repeats; forward: "
             "signed x displacement)")
    out = Table(title=title)
    for col in ("ground", "rollouts", "distance m", "forward m", "rmse rad", "rmse after learning", "fallen", "invalid",
                "overflow"):
        out.add_column(col, justify="right")
    for g in dict.fromkeys(table["ground"].tolist()):
        m = table["ground"] == g
        out.add_row(str(g), str(int(m.sum())), f"{table['distance'][m].mean():.3f} ± {table['distance'][m].std():.3f}",
                    f"{table['forward'][m].mean():+.3f} ± {table['forward'][m].std():.3f}",
                    f"{table['rmse'][m].mean():.3f} ± {table['rmse'][m].std():.3f}", f"{table['rmse_window'][m].mean():.3f}",
                    str(int(table["fallen"][m].sum())), str(int(table["invalid"][m].sum())), str(int(table["overflow"][m].sum())))
    _console(stderr=False).print(out)
    if args.csv:
        reproduce.write_table(Path(args.csv), table)
        _wrote(console, args.csv)
    return 0


def cmd_reproduce(args) -> int:
    scale = args.scale or "paper"
    out = Path(args.out) if args.out else Path("runs") / f"reproduce_{scale}_{time.strftime('%Y%m%d-%H%M%S')}"
    saved = out / reproduce.STUDY_FILE
    if saved.is_file():  # continuing a study: at its own scale
        scale = reproduce._saved_scale(saved)
        if args.scale is not None and args.scale != scale:
            raise config_lib.ConfigError(
                f"--scale {args.scale}: {out} holds a {scale}-scale study ({saved}); continue it without --scale "
                f"(or with --scale {scale}), or choose another --out")
    if saved.is_file() and args.config is None and not args.overrides:
        study = config_lib.load_study(saved, scale=scale)  # its saved settings
    else:
        study = config_lib.load_study(args.config, args.overrides, scale=scale)
    console = _console()
    runs = study.sweep.arm("adapt_in_evo").evolve.n_runs
    console.print(f"[bold]mjx-fable reproduce[/] {study.sweep.name} ({study.scale} scale, {runs} run(s) per arm) -> {out}")
    for arm, c in study.sweep.arms:
        console.print(f"  {arm}: {c.evolve.generations} generations x {_describe(c)}")
    t = study.study
    console.print(f"  tests: base {t.base_repeats} x {t.base_duration:g} s, grid {t.grid_robots} robots x "
                  f"{len(t.grid_frictions)} frictions x {t.grid_repeats} x {t.grid_duration:g} s, dynamic "
                  f"{t.dynamic_repeats} x {t.dynamic_duration:g} s")
    new_study = not (out / reproduce.STUDY_FILE).is_file()
    try:
        before = reproduce.load_stages(out)
    except files.FileError:  # reproduce.run names the bad file
        before = {}
    stages = reproduce.run(study, out, redo=args.redo, x64=args.x64, log=console.print, until=args.until)
    total = sum(reproduce.stage_wall(s) for k, s in stages.items() if k != "machine")
    console.print(f"done: {total:.1f} s of stages; report in {out / 'report.md'}")
    # What this invocation wrote: the study file when new, and the output of every stage it ran.
    ran = [name for name in reproduce.STAGES if name in stages and stages[name] != before.get(name)]
    where = {"evolve": "evolution", "report": "report.md"}
    _wrote(console, *([out / reproduce.STUDY_FILE] if new_study else []), *([out / reproduce.STAGES_FILE] if ran else []),
           *(out / where.get(name, name) for name in ran))
    return 0


def cmd_render(args) -> int:
    """`mjx-fable render SOURCE`: a video of a gait. SOURCE is a run folder or best_genome.json (the genome
    is evaluated now, with the trace the video replays) or a traces.npz of `reproduce` (replayed)."""
    render.check_gl()  # an unknown MUJOCO_GL: one line now, not after the evaluation
    console = _console()
    source = Path(args.source)
    size = render.parse_size(args.size)
    out = Path(args.out)
    if out.suffix.lower() not in render.VIDEO_SUFFIXES:
        raise config_lib.ConfigError(f"--out: {out} must end in {' or '.join(render.VIDEO_SUFFIXES)}")
    files.check_replaceable(out, args.force)
    files.check_writable(out.parent)
    if source.suffix == ".npz":
        traces = reproduce.load_traces(source)
        if args.trace is None and len(traces) != 1:
            raise config_lib.ConfigError(f"--trace: {source} holds {len(traces)} traces; pick one of {sorted(traces)}")
        name = args.trace if args.trace is not None else next(iter(traces))
        if name not in traces:
            raise config_lib.ConfigError(f"--trace: {name!r} not in {source}; it holds {sorted(traces)}")
        trace = traces[name]
        study_file = source.parent.parent / reproduce.STUDY_FILE
        cfg = (config_lib.load_study(study_file, scale=reproduce._saved_scale(study_file)).sweep.arms[0][1]
               if study_file.is_file() else config_lib.load(args.config, args.overrides))
        t = np.asarray(trace.get("t", []))
        if t.size < 2:
            raise config_lib.ConfigError(f"--trace: {name!r} in {source} has fewer than 2 records")
        fps = 1.0 / float(t[1] - t[0])
        title = name
    else:
        genome_path = _genome_file(source)
        saved = genome_path.parent / "config.yaml"
        base = args.config if args.config is not None else (saved if saved.is_file() else None)
        cfg0 = config_lib.load(base, args.overrides)
        dt = cfg0.robot.control_period
        steps = int(round(args.seconds / dt))
        if steps < 2 or abs(steps * dt - args.seconds) > 1e-9 * max(1.0, args.seconds):
            raise config_lib.ConfigError(f"--seconds: must be a whole number (>= 2) of control periods ({dt:g} s), got {args.seconds:g}")
        k = render.trace_every_for(args.fps, dt, steps)
        extra = [f"rollout.duration={args.seconds!r}", f"rollout.trace_every={k}", "rollout.window_start=0.0",
                 "rollout.window_end=null", "rollout.rmse_window_start=null"]
        if args.controller:
            extra.append(f"rollout.controller={args.controller}")
        cfg = config_lib.load(base, [*args.overrides, *extra])
        x, record = experiments.load_genome(genome_path, genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid), args.run)
        schedule = render.parse_friction(args.friction)
        late = [t for t, _ in schedule if t >= args.seconds]
        if late:
            raise config_lib.ConfigError(f"--friction: the switch at {late[0]:g} s lies past the rollout's end "
                                         f"(--seconds {args.seconds:g}); it would never happen")
        console.print(f"[bold]mjx-fable render[/] {genome_path} (run {record.get('run')}, {cfg.rollout.controller}): "
                      f"{args.seconds:g} s, damping {args.damping:g}, noise {args.noise:g}, friction {args.friction} -> {out}")
        trace, metrics = render.genome_trace(cfg, x, damping=args.damping, noise=args.noise, schedule=schedule, seed=args.seed)
        fps = render.frame_rate(dt, k)
        title = f"{genome_path.parent.name} ({cfg.rollout.controller})"
        console.print(f"rollout: distance {metrics['distance']:.3f} m, rmse {metrics['rmse']:.3f} rad"
                      + (", invalid (the video stops at the blow-up)" if metrics["invalid"] else ""))
    info = render.render_trace(render.render_model(cfg.robot), trace, out, fps, title, size)
    console.print(f"wrote {info['file']}: {info['frames']} frames at {info['fps']:g} fps ({info['seconds']:.1f} s, "
                  f"{info['bytes'] / 1e6:.2f} MB)", highlight=False)
    return 0


def cmd_bench(args) -> int:
    return bench.main(args)


def cmd_compare(args) -> int:
    console = _console()
    out = Path(args.out)
    doc = compare.compare(args.studies, out, args.force)
    groups = len({r["group"] for r in doc["runs"]})
    console.print(f"[bold]mjx-fable compare[/] {len(doc['studies'])} studies, {groups} groups"
                  + ("" if doc["same_grid_robots"] else " (grids of other robots: no cell-by-cell test)")
                  + (f", {len(doc['differences'])} test setting(s) differ" if doc["differences"] else ""))
    _wrote(console, out / "compare.md", out / "compare.json", out / "runs.csv", out / "figures" / "compare_distance.png")
    return 0




def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mjx-fable", description=__doc__.splitlines()[0])
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (warm starts; see mjx_fable.cache)")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="compilation cache folder (default: $MJX_FABLE_CACHE_DIR or ~/.cache/mjx_fable/jax)")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, config_help: str, overrides_help: str):
        sp.add_argument("--config", type=Path, default=None, help=config_help)
        sp.add_argument("overrides", nargs="*", help=overrides_help)

    run_config = ("YAML config (default: the config.yaml saved beside the genome, i.e. the run's own; the embedded "
                  "paper config only for a genome file without one)")

    ev = sub.add_parser("evolve", help="evolve a gait with CMA-ES (default: the paper's adapt-after-evo run)")
    common(ev, "YAML config or sweep file (default: the embedded paper config; with --resume the run's saved one)",
           "section.key=value overrides, e.g. evolve.generations=4 evolve.population=20")
    ev.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<name>_<time>)")
    ev.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    ev.set_defaults(fn=cmd_evolve)

    ea = sub.add_parser("evaluate", help="evaluate a saved genome on a grid of robot variants")
    ea.add_argument("genome", help="best_genome.json, or the run folder holding it")
    common(ea, run_config, "section.key=value overrides of the run's config, e.g. rollout.duration=20 "
           "robot.backend=mjx; with --experiment also the study's, e.g. study.grid_robots=5 study.grid_repeats=2")
    ea.add_argument("--damping", default=str(robot.NOMINAL_DAMPING), help="hip damping per robot, comma-separated (N m s/rad)")
    ea.add_argument("--noise", default="0.0", help="encoder noise per robot (fraction), one or one per robot")
    ea.add_argument("--friction", default="1.0", help="ground frictions, comma-separated (every robot meets each)")
    ea.add_argument("--repeats", type=int, default=1, help="repetitions with fresh noise draws")
    ea.add_argument("--run", type=int, default=None, help="which run of a multi-run file (default: the best)")
    ea.add_argument("--seed", type=int, default=0, help="key of the repeats' encoder-noise draws (default 0)")
    ea.add_argument("--json", default=None, help="also write the results to this JSON file")
    ea.add_argument("--x64", action="store_true",
                    help="evaluate in float64: results do not depend on the batch (float32 ones do, chaotically)")
    ea.add_argument("--experiment", default=None, choices=["base", "grid", "dynamic"],
                    help="run one of the paper's tests instead (with the cerebellum; study.key=value sets it, "
                         "e.g. study.grid_robots=15): base = nominal robot, grid = robots x frictions, "
                         "dynamic = friction 1 -> 0 -> 0.5")
    ea.add_argument("--csv", default=None, help="with --experiment: write the per-rollout table to this CSV (controller: "
                    "ARM/runR, the genome's arm or run folder and its run, tested with the cerebellum; friction: the "
                    "coefficient, or the schedule as t:mu,...)")
    ea.add_argument("--force", action="store_true",
                    help="let --json/--csv replace an existing file of a run or study (refused otherwise)")
    ea.set_defaults(fn=cmd_evaluate)

    rp = sub.add_parser("reproduce", help="the paper's whole protocol: evolutions, tests, statistics, figures, report")
    rp.add_argument("--out", default=None, help="output folder (default runs/reproduce_<scale>_<time>); an existing one continues")
    rp.add_argument("--scale", default=None, choices=list(config_lib.SCALES),
                    help="paper (default): the paper's budgets; quick: the same code path in minutes on a CPU, its "
                         "sizes applied on top of --config's (only overrides beat them); an existing study "
                         "continues at its own scale")
    rp.add_argument("--config", default=None, help="a sweep file with the arms adapt_after_evo/adapt_in_evo and a study section")
    rp.add_argument("--redo", default=None, help="rerun this stage and every later one (" + " ".join(reproduce.STAGES) + ")")
    rp.add_argument("--until", default=None, help="stop after this stage (e.g. simulate on a GPU, analyse elsewhere; "
                    "stages as for --redo)")
    rp.add_argument("--x64", action="store_true", help="run the tests after evolution in float64")
    rp.add_argument("overrides", nargs="*", help="overrides: study.grid_robots=30, evolve.n_runs=8, arms.adapt_in_evo.evolve.seed=1")
    rp.set_defaults(fn=cmd_reproduce)

    rd = sub.add_parser("render", help="a video of a gait (a saved genome evaluated now, or a reproduce trace replayed)")
    rd.add_argument("source", help="run folder or best_genome.json (evaluated), or a reproduce traces.npz (replayed)")
    common(rd, run_config, "section.key=value overrides of the run's config, e.g. robot.backend=mjx "
           "cerebellum.max_rfs=32 (--seconds, --controller and --friction set the rollout)")
    rd.add_argument("--trace", default=None, help="with a traces.npz: the trace to replay (its names are listed if omitted)")
    rd.add_argument("--controller", default=None, choices=["pid", "pid+cerebellum"],
                    help="controller of the evaluated rollout (default: the run's own)")
    rd.add_argument("--damping", type=float, default=robot.NOMINAL_DAMPING, help="hip damping (N m s/rad)")
    rd.add_argument("--noise", type=float, default=0.0, help="encoder noise (fraction)")
    rd.add_argument("--friction", default="1.0", help="a coefficient, or a schedule t:mu,... (e.g. 0:1,50:0,100:0.5)")
    rd.add_argument("--seconds", type=float, default=10.0, help="length of the evaluated rollout and the video")
    rd.add_argument("--fps", type=float, default=25.0, help="frames per second (one per trace record, real time)")
    rd.add_argument("--size", default="640x480", help="WIDTHxHEIGHT in pixels")
    rd.add_argument("--run", type=int, default=None, help="which run of a multi-run file (default: the best)")
    rd.add_argument("--seed", type=int, default=0, help="encoder-noise key")
    rd.add_argument("--out", default="gait.mp4", help="output video: .mp4 (H.264, every frame) or .gif (kept small: at "
                    "most 12.5 frames/s, every k-th frame in real time, one 64-colour palette; ~0.2 MB for 2 s at 640x480)")
    rd.add_argument("--force", action="store_true", help="let --out replace an existing file of a run or study")
    rd.set_defaults(fn=cmd_render)

    be = sub.add_parser("bench", help="throughput benchmark: rollout vs bare mjx.step vs native MuJoCo")
    be.add_argument("--batches", default="1,10,64,256", help="batch sizes, comma-separated")
    be.add_argument("--steps", type=int, default=200, help="control steps per timed rollout")
    be.add_argument("--out", default="bench.json", help="JSON output path")
    be.add_argument("--repeats", type=int, default=3, help="timed calls per measurement (median reported)")
    be.add_argument("--skip", default="", help="parts to leave out, comma-separated: rollout,mjx_step,native,generation")
    be.add_argument("--native-threads", type=int, default=None, help="native MuJoCo threads (default: MJX_FABLE_NATIVE_THREADS, else the cores this process may use)")
    be.add_argument("--gen-population", type=int, default=10,
                    help="population of the timed evolve.make_generation call (0: skip it)")
    be.add_argument("--seed", type=int, default=0, help="key of the benchmarked genomes and noise draws (default 0)")
    be.add_argument("--show", default=None, help="print the table of a saved bench JSON and run nothing")
    be.add_argument("--markdown", action="store_true", help="print the table as markdown (for BENCHMARKS.md)")
    be.add_argument("--part", default="throughput",
                    choices=["throughput", "settings", "warm-start", "backends", "sweep", "crossing", "controller", "all"],
                    help="throughput (default): rollout vs bare mjx.step vs native per batch; settings: the physics "
                         "settings table (first batch = throughput batch, the others latency); warm-start: cold vs "
                         "warm compile in two fresh processes; backends: robot.backend=mjx vs native per batch; sweep: "
                         "the paper's two-arm sweep at --seeds per arm on each of --backends; crossing: what a native "
                         "control step pays beyond the physics, by FFI handler and by callback (try --batches "
                         "1,10,64); controller: PID + cerebellum against PID alone per control step, alternately in "
                         "one process (try --batches 10,64 robot.backend=native); all: every "
                         "part, each into OUT_<part>.json")
    be.add_argument("--settings", default=None, help="with --part settings: indices into bench_settings.SETTINGS")
    be.add_argument("--controller", default=None, choices=["pid", "pid+cerebellum"],
                    help="with --part settings: the rollout's controller (default pid+cerebellum)")
    be.add_argument("--seeds", default=None, help="with --part sweep: seeds per arm, comma-separated (default 1,10,100)")
    be.add_argument("--backends", default=None, help="with --part sweep: physics backends to time (default mjx,native)")
    be.add_argument("--horizon", type=float, default=None, help="with --part sweep: seconds per evaluation (default 12)")
    be.add_argument("--generations", type=int, default=None, help="with --part sweep: generations timed, >= 2 (default 2)")
    be.add_argument("--force", action="store_true", help="let --out replace an existing file of a run or study")
    be.add_argument("overrides", nargs="*", help="config overrides for the benchmarked robot, e.g. robot.cone=pyramidal")
    be.set_defaults(fn=cmd_bench)

    cp = sub.add_parser("compare", help="the winners of several reproduce folders side by side, test by test")
    cp.add_argument("studies", nargs="+", help="reproduce folders, each FOLDER or FOLDER=LABEL (at least two)")
    cp.add_argument("--out", default="compare", help="output folder: compare.md, compare.json, runs.csv, figures/")
    cp.add_argument("--force", action="store_true", help="let --out replace a comparison inside a run or study folder")
    cp.set_defaults(fn=cmd_compare)
    return p


# A `section.key=value` override (or a top-level `key=value`, e.g. name=x; `arms.NAME.section.key=value`).
_OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*(\.[A-Za-z0-9_-]+)*=")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, with `section.key=value` overrides anywhere after the command (argparse takes
    only the ones right after the positional arguments; the rest come back unrecognised and join them,
    in order). Anything else unrecognised is argparse's usual error."""
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    bad = [a for a in rest if not _OVERRIDE.match(a)]
    if bad:
        parser.error(f"unrecognized arguments: {' '.join(bad)}")
    if rest:
        args.overrides = [*args.overrides, *rest]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not args.no_cache:
        cache.enable(args.cache_dir)
    try:
        return args.fn(args)
    except (config_lib.ConfigError, files.FileError, FileNotFoundError, FileExistsError) as e:
        print(f"mjx-fable {args.command}: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - only out-of-memory is turned into a line; the rest is re-raised
        if not _out_of_memory(e):
            raise
        print(f"mjx-fable {args.command}: error: out of memory ({_first_line(e)}); lower {_to_lower(args)}", file=sys.stderr)
        return 2


def _out_of_memory(e: BaseException) -> bool:
    """numpy's MemoryError, or XLA's RESOURCE_EXHAUSTED (jax's JaxRuntimeError / XlaRuntimeError): what the
    memory estimate (mjx_fable.memory) did not foresee."""
    if isinstance(e, MemoryError):
        return True
    return type(e).__name__ in ("JaxRuntimeError", "XlaRuntimeError") and "RESOURCE_EXHAUSTED" in str(e)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


def _to_lower(args) -> str:
    """The options that size what a command allocates, for an out-of-memory line."""
    if args.command == "evolve":
        return "evolve.population (or evolve.n_runs, the variants)"
    if args.command == "evaluate":
        if getattr(args, "experiment", None):
            return "study.max_batch (or the test's sizes, e.g. study.grid_robots, study.grid_repeats)"
        return "--repeats (or the robots and frictions: --damping, --noise, --friction)"
    if args.command == "reproduce":
        return "study.max_batch, evolve.population or the tests' sizes (study.grid_robots, study.grid_repeats)"
    if args.command == "render":
        return "--seconds, --fps or --size"
    return "--batches"


if __name__ == "__main__":
    sys.exit(main())
