"""What each command of `mjx-fable` does: `evolve | evaluate | reproduce | render | bench | compare`.

`mjx_fable.cli` parses the command line and imports this module only for the command that runs (it
loads the whole stack: jax, MuJoCo, pandas, matplotlib), so that `--help` and argument errors answer at
once. Each `cmd_*` takes the parsed arguments and returns the exit status; input errors are raised
(ConfigError, FileError) and printed by the CLI as one line.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from mjx_fable import bench, cache, evolve, experiments, files, genome, physics, render, robot, runfolder

from mjx_fable import problem as problem_lib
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


def _describe(cfg: config_lib.ExperimentConfig) -> str:
    e = cfg.evolve
    return (
        f"{e.population} individuals x {cfg.variants.n_robots * len(cfg.variants.friction)} variants"
        f"{f' x {e.fitness_draws} noise draws' if e.fitness_draws > 1 else ''}"
        f" x {cfg.rollout.duration:g} s ({e.n_runs} run{'s' if e.n_runs > 1 else ''}, {e.strategy})"
    )


def cmd_evolve(args) -> int:
    base = args.config
    if args.resume:
        if args.out is None:
            raise config_lib.ConfigError("--resume needs --out DIR (the folder of the run to continue)")
        if base is None:
            for saved in (Path(args.out) / runfolder.SWEEP_FILE, Path(args.out) / "config.yaml"):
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
        task = None
        per_generation = sum(problem_lib.generation_batch(c) for _, c in (sweep.arms if sweep else [("", cfg)]))

        def started(g, total):
            # The bar appears with the first generation this process runs (a resume starts where it stopped; a
            # run with nothing left to do shows none); its elapsed time ticks through a long generation.
            nonlocal task
            first = task is None
            if first:
                task = bar.add_task("", total=total, completed=g)
                bar.console.print(f"generation {g}: evaluating {per_generation:,} rollouts (the first generation "
                                  "compiles; a line per generation follows)", highlight=False)
            bar.update(task, description=f"generation {g}{' (compiling)' if first else ''}: {per_generation:,} rollouts")

        def progress(done, total, rows):
            bar.update(task, completed=done, description="generations")
            for arm, row in (rows.items() if sweep else [("", rows)]):
                bar.console.print((f"{arm:>16s}  " if arm else "") + format_generation(row))

        if sweep:
            results = evolve.run_sweep(sweep, out, resume=args.resume, progress=progress, started=started)
        else:
            results = {"": evolve.run(cfg, out, resume=args.resume, progress=progress, started=started)}
    first = next(iter(results.values()))
    if first.resumed_at >= first.generations:
        console.print(f"nothing to do: {out} already holds all {first.generations} generations (raise "
                      "evolve.generations with --resume to extend it)", highlight=False)
        _console(stderr=False).print(evolve_summary(results))
        return 0
    console.print(f"done in {first.wall_s:.1f} s")
    _console(stderr=False).print(evolve_summary(results))
    if sweep and len(results) > 1:
        _console(stderr=False).print(sweep_comparison(results))
    for result in results.values():
        _wrote(console, *(result.out / f for f in ("config.yaml", "generations.jsonl", runfolder.INDIVIDUALS_FILE,
                                                   "best_genome.json", f"{runfolder.FITNESS_FIGURE}.png",
                                                   f"{runfolder.FITNESS_FIGURE}.csv")))
    _wrote(console, *(out / f for f in ((runfolder.SWEEP_FILE,) if sweep else ()) + (runfolder.CHECKPOINT_FILE,)))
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
    # Options that belong to the other mode are refused, not ignored (nothing would be written).
    if args.csv is not None and args.experiment is None:
        raise config_lib.ConfigError("--csv: writes the per-rollout table of a test, so it needs --experiment "
                                     "base|grid|dynamic (the evaluation on robots x frictions writes --json)")
    if args.experiment is not None:
        for flag, value in (("--json", args.json), ("--damping", args.damping), ("--noise", args.noise),
                            ("--friction", args.friction), ("--repeats", args.repeats)):
            if value is not None:
                raise config_lib.ConfigError(f"{flag}: not with --experiment (the test sets its robots and repetitions: "
                                             "study.key=value; its per-rollout table is --csv FILE)")
    elif args.scale is not None:
        raise config_lib.ConfigError("--scale: sizes the study's tests, so it needs --experiment base|grid|dynamic")
    genome_path = _genome_file(Path(args.genome))
    saved = genome_path.parent / "config.yaml"
    base = args.config if args.config is not None else (saved if saved.is_file() else None)
    if args.experiment is not None:
        return _evaluate_experiment(args, genome_path, base)
    cfg = config_lib.load(base, args.overrides)
    given = lambda value, default: default if value is None else value  # noqa: E731
    damping = _parse_floats(given(args.damping, str(robot.NOMINAL_DAMPING)), "damping")
    noise = _parse_floats(given(args.noise, "0.0"), "noise")
    if len(noise) == 1 and len(damping) > 1:
        noise = noise * len(damping)
    friction = _parse_floats(given(args.friction, "1.0"), "friction")
    repeats = given(args.repeats, 1)
    if args.json:
        files.check_output_file(args.json, "--json", args.force)  # before compiling
    console = _console()
    n = repeats * len(damping) * len(friction)
    console.print(f"[bold]mjx-fable evaluate[/] {genome_path}: {len(damping)} robot(s) x {len(friction)} friction(s) x "
                  f"{repeats} repeat(s) = {n} rollouts x {cfg.rollout.duration:g} s "
                  f"({'float64' if args.x64 else 'float32'}, {cfg.rollout.controller})")
    t0 = time.perf_counter()
    with _progress(console) as bar:
        task = bar.add_task("evaluating in one call (compiled first)", total=None)
        res = experiments.evaluate_genome(
            cfg, genome_path, damping, noise, friction, repeats=repeats, run=args.run, seed=args.seed, x64=args.x64
        )
        bar.update(task, total=n, completed=n, description="evaluated")
    console.print(f"evaluated {n} rollouts in {time.perf_counter() - t0:.1f} s")
    table = Table(title=f"{genome_path} ({cfg.rollout.duration:g} s, {repeats} repeats, {res['dtype']};"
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
    study = config_lib.load_tests(study_over, args.scale or "paper", cfg.robot)
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    x, record = experiments.load_genome(genome_path, gspec, args.run)
    run = int(record.get("run") or 0)
    # The genome's origin: its arm (a sweep's arm folder) or run folder, and its run, tested with the cerebellum.
    arm = genome_path.parent.name if (genome_path.parent / "config.yaml").is_file() else cfg.name
    ctrl = experiments.Controller(f"{arm}/run{run}", arm, run, cfg, np.asarray(x, np.float32))
    if args.csv:
        files.check_output_file(args.csv, "--csv", args.force)  # before compiling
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

        table = fn([ctrl], study, args.x64, progress=progress).table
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
        scale = config_lib.study_scale(saved)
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
    if stages.get("report", {}).get("done"):
        console.print(f"done: {total:.1f} s of stages; report in {out / 'report.md'}", highlight=False)
    else:  # stopped by --until: no report yet
        left = [name for name in reproduce.STAGES if not stages.get(name, {}).get("done")]
        console.print(f"stopped: {total:.1f} s of stages; {', '.join(left)} not run yet (the same command without "
                      "--until runs them and writes report.md)", highlight=False)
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
    out = render.check_out(Path(args.out), args.force)
    if source.suffix == ".npz":
        traces = reproduce.load_traces(source)
        if args.trace is None and len(traces) != 1:
            raise config_lib.ConfigError(f"--trace: {source} holds {len(traces)} traces; pick one of {sorted(traces)}")
        name = args.trace if args.trace is not None else next(iter(traces))
        if name not in traces:
            raise config_lib.ConfigError(f"--trace: {name!r} not in {source}; it holds {sorted(traces)}")
        trace = traces[name]
        study_file = source.parent.parent / reproduce.STUDY_FILE
        cfg = (config_lib.load_study(study_file, scale=config_lib.study_scale(study_file)).sweep.arms[0][1]
               if study_file.is_file() else config_lib.load(args.config, args.overrides))
        t = np.asarray(trace.get("t", []))
        if t.size < 2:
            raise config_lib.ConfigError(f"--trace: {name!r} in {source} has fewer than 2 records")
        render.check_frames_memory(t.size, size)
        fps = 1.0 / float(t[1] - t[0])
        title = name
    else:
        genome_path = _genome_file(source)
        saved = genome_path.parent / "config.yaml"
        base = args.config if args.config is not None else (saved if saved.is_file() else None)
        cfg0 = config_lib.load(base, args.overrides)
        dt = cfg0.robot.control_period
        # Every option is checked here, before the rollout (which compiles for a minute).
        steps = render.rollout_steps(args.seconds, dt)
        k = render.trace_every_for(args.fps, dt, steps)
        render.check_robot(args.damping, args.noise)
        schedule = render.parse_friction(args.friction)
        render.check_schedule(schedule, args.seconds)
        render.check_frames_memory(steps // k, size)
        extra = [f"rollout.duration={args.seconds!r}", f"rollout.trace_every={k}", "rollout.window_start=0.0",
                 "rollout.window_end=null", "rollout.rmse_window_start=null"]
        if args.controller:
            extra.append(f"rollout.controller={args.controller}")
        cfg = config_lib.load(base, [*args.overrides, *extra])
        x, record = experiments.load_genome(genome_path, genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid), args.run)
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
    header, rows = compare.summary(doc)
    table = Table(title="distance per test (m): each run's winner's mean over the test; per group the median over "
                        "its runs (min-max); grid q25: the lower quartile of a winner's robot x friction cells")
    for i, col in enumerate(header):
        table.add_column(col, justify="left" if i == 0 else "right")
    for row in rows:
        table.add_row(*row)
    _console(stderr=False).print(table)
    _wrote(console, out / "compare.md", out / "compare.json", out / "runs.csv", out / "figures" / "compare_distance.png")
    return 0


COMMANDS = {"evolve": cmd_evolve, "evaluate": cmd_evaluate, "reproduce": cmd_reproduce, "render": cmd_render,
            "bench": cmd_bench, "compare": cmd_compare}


def run(args) -> int:
    """Run the command `args.command` (mjx_fable.cli's parse): the environment it reads is checked first
    (MJX_FABLE_FAULT, the native physics' variables), then the compilation cache is turned on (unless
    --no-cache), then the command runs."""
    files.fault_spec()
    physics.check_environment()
    if not args.no_cache:
        cache.enable(args.cache_dir)
    return COMMANDS[args.command](args)
