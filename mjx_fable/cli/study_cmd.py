"""`mjx-fable reproduce` (the paper's protocol as stages, mjx_fable.study.reproduce) and `mjx-fable
compare` (several studies' winners side by side, mjx_fable.study.compare)."""

from __future__ import annotations

import time
from pathlib import Path

from rich.table import Table

from mjx_fable import files
from mjx_fable.cli import common
from mjx_fable.study import compare, reproduce


def cmd_reproduce(args) -> int:
    scale = args.scale or "paper"
    out = Path(args.out) if args.out else Path("runs") / f"reproduce_{scale}_{time.strftime('%Y%m%d-%H%M%S')}"
    study = reproduce.study_for(out, args.config, args.overrides, args.scale)
    console = common.console()
    runs = study.sweep.arm("adapt_in_evo").evolve.n_runs
    console.print(f"[bold]mjx-fable reproduce[/] {study.sweep.name} ({study.scale} scale, {runs} run(s) per arm) -> {out}")
    for arm, c in study.sweep.arms:
        console.print(f"  {arm}: {c.evolve.generations} generations x {common.describe(c)}")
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
    common.wrote(console, *([out / reproduce.STUDY_FILE] if new_study else []), *([out / reproduce.STAGES_FILE] if ran else []),
           *(out / where.get(name, name) for name in ran))
    return 0


def cmd_compare(args) -> int:
    console = common.console()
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
    common.console(stderr=False).print(table)
    common.wrote(console, out / "compare.md", out / "compare.json", out / "runs.csv", out / "figures" / "compare_distance.png")
    return 0
