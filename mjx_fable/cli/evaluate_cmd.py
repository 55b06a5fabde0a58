"""`mjx-fable evaluate`: a saved genome on robots x frictions (experiments.evaluate_genome), or one of
the study's tests (`--experiment base|grid|dynamic`)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from rich.table import Table

from mjx_fable import config as config_lib

from mjx_fable import study_config
from mjx_fable import experiments, files, genome, robot, runfolder
from mjx_fable.cli import common
from mjx_fable.study import reproduce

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
    genome_path = runfolder.genome_file(Path(args.genome))
    saved = genome_path.parent / "config.yaml"
    base = args.config if args.config is not None else (saved if saved.is_file() else None)
    if args.experiment is not None:
        return _evaluate_experiment(args, genome_path, base)
    cfg = config_lib.load(base, args.overrides)
    given = lambda value, default: default if value is None else value  # noqa: E731
    damping = common.parse_floats(given(args.damping, str(robot.NOMINAL_DAMPING)), "damping")
    noise = common.parse_floats(given(args.noise, "0.0"), "noise")
    if len(noise) == 1 and len(damping) > 1:
        noise = noise * len(damping)
    friction = common.parse_floats(given(args.friction, "1.0"), "friction")
    repeats = given(args.repeats, 1)
    if args.json:
        files.check_output_file(args.json, "--json", args.force)  # before compiling
    console = common.console()
    n = repeats * len(damping) * len(friction)
    console.print(f"[bold]mjx-fable evaluate[/] {genome_path}: {len(damping)} robot(s) x {len(friction)} friction(s) x "
                  f"{repeats} repeat(s) = {n} rollouts x {cfg.rollout.duration:g} s "
                  f"({'float64' if args.x64 else 'float32'}, {cfg.rollout.controller})")
    t0 = time.perf_counter()
    with common.progress_bar(console) as bar:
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
    common.console(stderr=False).print(table)
    if args.json:
        files.write_json(args.json, res)
        common.wrote(console, args.json)
    return 0


def _evaluate_experiment(args, genome_path: Path, base) -> int:
    """`mjx-fable evaluate GENOME --experiment base|grid|dynamic`: one of the paper's tests on one saved
    genome, with the cerebellum, at the study's settings (`study.key=value` overrides them)."""
    study_over = [o for o in args.overrides if o.split("=", 1)[0].strip().startswith("study.")]
    cfg = config_lib.load(base, [o for o in args.overrides if o not in study_over])
    study = study_config.load_tests(study_over, args.scale or "paper", cfg.robot)
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    x, record = experiments.load_genome(genome_path, gspec, args.run)
    run = int(record.get("run") or 0)
    # The genome's origin: its arm (a sweep's arm folder) or run folder, and its run, tested with the cerebellum.
    arm = genome_path.parent.name if (genome_path.parent / "config.yaml").is_file() else cfg.name
    ctrl = experiments.Controller(f"{arm}/run{run}", arm, run, cfg, np.asarray(x, np.float32))
    if args.csv:
        files.check_output_file(args.csv, "--csv", args.force)  # before compiling
    fn = experiments.STUDY_TESTS[args.experiment].run
    n, duration, _ = experiments.study_test_sizes(study, 1)[args.experiment]
    console = common.console()
    console.print(f"[bold]mjx-fable evaluate[/] {genome_path} (run {run}): the {args.experiment} test with the cerebellum, "
                  f"{n} rollouts x {duration:g} s")
    t0 = time.perf_counter()
    with common.progress_bar(console) as bar:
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
    common.console(stderr=False).print(out)
    if args.csv:
        reproduce.write_table(Path(args.csv), table)
        common.wrote(console, args.csv)
    return 0
