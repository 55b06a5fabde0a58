"""`mjx-fable evolve`: an evolution or a sweep into a run folder (mjx_fable.evolve), with a line per
generation and the best per run at the end."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from mjx_fable import config as config_lib
from mjx_fable import evolve, runfolder
from mjx_fable import problem as problem_lib
from mjx_fable.cli import common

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
    console = common.console()
    generations = cfg.evolve.generations
    if sweep:
        console.print(f"[bold]mjx-fable evolve[/] sweep {name}: {generations} generations, {len(sweep.arms)} arms -> {out}")
        for arm, c in sweep.arms:
            console.print(f"  {arm}: {common.describe(c)}")
    else:
        console.print(f"[bold]mjx-fable evolve[/] {name}: {generations} generations x {common.describe(cfg)} -> {out}")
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
        common.console(stderr=False).print(evolve_summary(results))
        return 0
    console.print(f"done in {first.wall_s:.1f} s")
    common.console(stderr=False).print(evolve_summary(results))
    if sweep and len(results) > 1:
        common.console(stderr=False).print(sweep_comparison(results))
    for result in results.values():
        common.wrote(console, *(result.out / f for f in ("config.yaml", "generations.jsonl", runfolder.INDIVIDUALS_FILE,
                                                   "best_genome.json", f"{runfolder.FITNESS_FIGURE}.png",
                                                   f"{runfolder.FITNESS_FIGURE}.csv")))
    common.wrote(console, *(out / f for f in ((runfolder.SWEEP_FILE,) if sweep else ()) + (runfolder.CHECKPOINT_FILE,)))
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
            row = [str(r), common.fmt(rec["distance_m"], ".3f"), "–" if gen is None else str(gen), common.fmt(rec["rmse_rad"], ".3f")]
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
        table.add_row(arm, str(len(d)), common.fmt(common.finite(np.nanmax(d)), ".3f"), common.fmt(common.finite(np.nanmedian(d)), ".3f"),
                      common.fmt(common.finite(np.nanmin(d)), ".3f"), str(i), "–" if gens[i] is None else str(gens[i]))
    return table


def format_generation(row: dict) -> str:
    """One line of `mjx-fable evolve`'s progress for a generations.jsonl row."""
    line = (
        f"gen {row['generation']:3d}  best {common.fmt(row['best_distance'], '.3f')} m"
        f"  mean {common.fmt(row['mean_distance'], '.3f')} m  best-so-far {common.fmt(row['best_so_far'], '.3f')} m"
        f"  rmse {common.fmt(row['best_rmse'], '.3f')} rad  std {common.fmt(row['std'], '.3f')}"
        f"  invalid {row['invalid']}  {row['wall_s']:.1f} s"
    )
    if row.get("not_told"):
        line += f"  (no valid rollout in {row['not_told']} run(s): strategy not told)"
    return line
