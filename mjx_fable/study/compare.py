"""`mjx-fable compare`: the winners of several study folders side by side, test by test.

A `reproduce` folder compares its own two arms. Whether another way of evolving beats them (for
example robustness put into the fitness, configs/reproduce_robust.yaml) needs the winners of two or
more studies in one table. Every number here is read from the studies' stage tables
(base/grid/dynamic table.csv); nothing is simulated.

The unit is a **group**, one arm of one study ("LABEL: ARM"), holding that study's S runs (one winner
each). Per test (the base comparison, the grid per friction and pooled, the dynamic-friction test):

- each run's winner's mean distance over the test's rollouts, and the rollouts where it fell;
- per group, the median over its runs (and min-max for S > 1);
- the grid's lower quartile over a winner's robot x friction cells (each cell the mean over the
  repetitions): the robustness score a quantile fitness aims at, measured on the grid's unseen robots;
- per pair of groups A, B: of the S_A x S_B pairs of their runs, how many A walks farther in (a
  count, not paired by run index: runs of different studies share nothing but their index), and the
  two-sided Mann-Whitney U test over their run means (`scipy.stats.mannwhitneyu`, exact for small
  samples; with one run in each group there is no test);
- on the grid, where both studies tested the same robots (the same damping and noise per robot index,
  the same frictions), every pair of runs compared cell by cell: the two-sided Wilcoxon signed-rank
  test over the matched robot x friction cells (`scipy.stats.wilcoxon`), counted as A significantly
  farther (p < 0.05 and A's median cell difference > 0), B significantly farther, or neither.

Studies whose tests differ (another grid seed, durations, repetitions, robot settings) are still
compared, and the report lists every setting that differs first; the cell-by-cell test needs the same
robots and is left out (with the reason) otherwise.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pandas as pd

from mjx_fable import config as config_lib

from mjx_fable import study_config
from mjx_fable import experiments, files, plots
from mjx_fable.study import records, stats

ALPHA = 0.05  # the cell-by-cell test's significance level
OUTPUTS = ("compare.md", "compare.json", "runs.csv", "figures/compare_distance.png", "figures/compare_distance.csv")
TESTS = ("base", "grid", "dynamic")  # the stage tables read, in report order
GRID_ALL = "grid, all μ"  # the pooled grid's test name
# Columns read beyond the stage table's own: falls, and the grid robots' damping and noise (matched grids).
COLUMNS = (*records.TABLE_COLUMNS, "fallen", "hip_damping", "noise_level")
# Study settings that change how a test is run, not what it measures: not listed as differences.
OPERATIONAL = {"max_batch", "shard", "video_runs", "trace_every", "select_top", "select_repeats"}
ROBOT_OPERATIONAL = {"backend"}


def parse_studies(specs: list[str]) -> list[tuple[str, Path]]:
    """`FOLDER` or `FOLDER=LABEL` per study -> (label, folder); the label defaults to the folder's name.
    Raises ConfigError for fewer than two studies, a folder that is not a reproduce folder, or a repeated
    label."""
    studies = []
    for spec in specs:
        folder, _, label = spec.partition("=")
        path = Path(folder)
        label = label.strip() or path.resolve().name
        if any(not ch.isprintable() for ch in label):
            raise config_lib.ConfigError(f"compare: the label {label!r} holds a control character (a newline?)")
        if not (path / records.STUDY_FILE).is_file():
            raise config_lib.ConfigError(f"{path}: no {records.STUDY_FILE}: not a `mjx-fable reproduce` folder")
        studies.append((label, path))
    labels = [lab for lab, _ in studies]
    if len(studies) < 2:  # (one study's two arms are its own report.md)
        raise config_lib.ConfigError(f"compare: need two or more study folders, got {len(studies)}")
    dup = sorted({lab for lab in labels if labels.count(lab) > 1})
    if dup:
        raise config_lib.ConfigError(f"compare: the label(s) {dup} name more than one study; give each a label "
                                     "as FOLDER=LABEL")
    return studies


def load_tables(studies: list[tuple[str, Path]]) -> pd.DataFrame:
    """Every study's base, grid and dynamic tables in one long table with the columns `study`, `group`
    (LABEL: ARM) and `test` (base | grid | dynamic) added. A missing or damaged table is the FileError
    or FileNotFoundError of records.read_table, naming the file."""
    frames = []
    for label, path in studies:
        saved = path / records.STUDY_FILE
        study = study_config.load_study(saved, scale=study_config.study_scale(saved))
        sizes = experiments.study_test_sizes(study.study, 2 * study.sweep.arm("adapt_in_evo").evolve.n_runs)
        for test in TESTS:
            df = records.read_table(path / test / "table.csv", COLUMNS, rows=sizes[test][0])
            df = df.assign(study=label, group=[f"{label}: {a}" for a in df["arm"]], test=test)
            frames.append(df)
    return pd.concat(frames, ignore_index=True)


def setting_differences(studies: list[tuple[str, Path]]) -> list[str]:
    """The test settings (the `study` section, less OPERATIONAL, and every arm's `robot` section, less
    its backend) in which a study differs from the first one, one line each."""
    def settings(path: Path) -> dict:
        data = config_lib.read_yaml(path / records.STUDY_FILE)
        flat = {f"study.{k}": v for k, v in (data.get("study") or {}).items() if k not in OPERATIONAL}
        for arm, cfg in (data.get(config_lib.ARMS_KEY) or {}).items():
            flat.update({f"arms.{arm}.robot.{k}": v for k, v in (cfg.get("robot") or {}).items()
                         if k not in ROBOT_OPERATIONAL})
        return flat

    (first, first_path), *rest = studies
    ref = settings(first_path)
    lines = []
    for label, path in rest:
        other = settings(path)
        for key in sorted(set(ref) | set(other)):
            if ref.get(key, _UNRECORDED) != other.get(key, _UNRECORDED):
                lines.append(f"{label}: `{key}` = {_shown(other, key)} ({first}: {_shown(ref, key)})")
    return lines


_UNRECORDED = object()


def _shown(settings: dict, key: str) -> str:
    """A setting as the report shows it; one a study's file lacks was written before the key existed."""
    return repr(settings[key]) if key in settings else "not recorded, an older study"


def same_grid_robots(table: pd.DataFrame) -> tuple[bool, str]:
    """Whether every study's grid tested the same robots at the same frictions: per (robot, ground) the
    same hip damping and encoder noise (to 1e-9). Returns (same, why not)."""
    grid = table[table["test"] == "grid"]
    cells = {}
    for study, sub in grid.groupby("study", sort=False):
        cells[study] = sub.groupby(["robot", "ground"])[["hip_damping", "noise_level"]].first()
    (first, ref), *rest = cells.items()
    for study, c in rest:
        if not c.index.equals(ref.index):
            return False, f"{study}'s grid has other robot x friction cells than {first}'s"
        if not np.allclose(c.to_numpy(float), ref.to_numpy(float), rtol=0.0, atol=1e-9):
            return False, f"{study}'s grid robots have other hip damping / noise than {first}'s (another grid seed?)"
    return True, ""


def _tests(table: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """(name, rows) per reported test: base, grid μ=f per friction, grid (all frictions), dynamic."""
    grid = table[table["test"] == "grid"]
    out = [("base", table[table["test"] == "base"])]
    for mu in sorted(pd.unique(grid["ground"].astype(float))):
        out.append((f"grid μ={mu:g}", grid[np.isclose(grid["ground"].astype(float), mu, rtol=0.0, atol=1e-12)]))
    out += [(GRID_ALL, grid), ("dynamic", table[table["test"] == "dynamic"])]
    return out


def grid_cells(table: pd.DataFrame) -> pd.Series:
    """Each grid robot x friction cell's mean distance over its repetitions, indexed by group, run,
    robot and ground: what the grid's lower quartile and the cell-by-cell test read."""
    grid = table[table["test"] == "grid"]
    return grid.groupby(["group", "run", "robot", "ground"])["distance"].mean()  # sorted: fast .loc


def run_values(table: pd.DataFrame, cells: pd.Series) -> pd.DataFrame:
    """One row per test, group and run: `distance` (the winner's mean over the test's rollouts),
    `fallen` and `rollouts` (counts), `rmse` (mean), and for the pooled grid `grid_q25` (the lower
    quartile of its robot x friction cell means, `cells` from grid_cells; NaN elsewhere)."""
    rows = []
    for name, sub in _tests(table):
        for (group, run), r in sub.groupby(["group", "run"], sort=False):
            q25 = np.nan
            if name == GRID_ALL:
                q25 = float(np.percentile(cells.loc[(group, run)], 25.0))
            rows.append({"test": name, "group": group, "run": int(run), "distance": float(r["distance"].mean()),
                         "fallen": int(r["fallen"].astype(bool).sum()), "rollouts": int(len(r)),
                         "rmse": float(r["rmse"].mean()), "grid_q25": q25})
    return pd.DataFrame(rows)


def pairwise(cells: pd.Series, values: pd.DataFrame, cell_test: bool) -> list[dict]:
    """Per pair of groups (in order of appearance) and test: `wins` / `losses` / `ties` of A over B
    across all S_A x S_B pairs of runs, the Mann-Whitney p over their run means (None when both hold one
    run), and for the pooled grid with `cell_test` the Wilcoxon counts `cells_a`, `cells_b`,
    `cells_neither` over the pairs of runs (None without it), on `cells` (grid_cells)."""
    groups = list(pd.unique(values["group"]))
    out = []
    for a, b in itertools.combinations(groups, 2):
        for name in pd.unique(values["test"]):
            va = values[(values["test"] == name) & (values["group"] == a)].set_index("run")["distance"]
            vb = values[(values["test"] == name) & (values["group"] == b)].set_index("run")["distance"]
            diff = va.to_numpy()[:, None] - vb.to_numpy()[None, :]
            row = {"a": a, "b": b, "test": name, "pairs": int(diff.size), "wins": int((diff > 0).sum()),
                   "losses": int((diff < 0).sum()), "ties": int((diff == 0).sum()), "mann_whitney_p": None,
                   "cells_a": None, "cells_b": None, "cells_neither": None}
            row["mann_whitney_p"] = stats.mann_whitney_p(va, vb)
            if cell_test and name == GRID_ALL:
                counts = {"cells_a": 0, "cells_b": 0, "cells_neither": 0}
                for ra, rb in itertools.product(va.index, vb.index):
                    counts["cells_" + stats.wilcoxon_side((cells.loc[(a, ra)] - cells.loc[(b, rb)]).to_numpy(), ALPHA)] += 1
                row.update(counts)
            out.append(row)
    return out


def _cell(v: pd.Series, digits: int = 2) -> str:
    v = v.to_numpy(float)
    if v.size == 1:
        return f"{v[0]:.{digits}f}"
    return f"{np.median(v):.{digits}f} ({np.min(v):.{digits}f}-{np.max(v):.{digits}f})"


def distance_rows(values: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """The distance per test and group (compare.md's first table, and what `mjx-fable compare` prints):
    the header and a row per group (runs, each test's median over the runs with min-max, grid q25)."""
    groups = list(pd.unique(values["group"]))
    tests = list(pd.unique(values["test"]))
    runs = values.groupby("group")["run"].nunique()
    rows = []
    for g in groups:
        v = values[values["group"] == g]
        rows.append([g, str(runs[g]), *[_cell(v[v["test"] == t]["distance"]) for t in tests],
                     _cell(v[v["test"] == GRID_ALL]["grid_q25"])])
    return ["group", "runs", *tests, "grid q25"], rows


def summary(doc: dict) -> tuple[list[str], list[list[str]]]:
    """distance_rows of a compare.json document (what `mjx-fable compare` prints)."""
    return distance_rows(pd.DataFrame(doc["runs"]))


def _md(text) -> str:
    """A value in a Markdown table cell: its `|` escaped (a label may hold one) and on one line."""
    return " ".join(str(text).splitlines()).replace("|", "\\|")


def render(studies, values: pd.DataFrame, pairs: list[dict], differences: list[str], cell_note: str) -> str:
    """compare.md."""
    groups = list(pd.unique(values["group"]))
    tests = list(pd.unique(values["test"]))
    lines = ["# Studies compared", "",
             "| label | folder |", "|---|---|", *[f"| {_md(lab)} | `{_md(path)}` |" for lab, path in studies], ""]
    if differences:
        lines += ["**The studies' tests differ** (from the first study):", "", *[f"- {_md(d)}" for d in differences], ""]
    else:
        lines += ["The studies ran the same tests (the `study` settings and the arms' robots agree).", ""]
    lines += ["## Distance per test", "",
              "Each run's winner's mean distance (m) over the test's rollouts; per group the median over its "
              "runs, with min-max over the runs where it has more than one. `grid q25`: the lower quartile of a "
              "winner's robot x friction cell means (the grid's unseen robots), the robustness a quantile fitness "
              "aims at.", "",
              "| group | runs | " + " | ".join(tests) + " | grid q25 |",
              "|---|---:|" + "---:|" * (len(tests) + 1)]
    lines += ["| " + " | ".join(_md(c) for c in row) + " |" for row in distance_rows(values)[1]]
    lines += ["", "## Falls", "", "Rollouts that ended fallen (over all of a group's runs) / rollouts.", "",
              "| group | " + " | ".join(t for t in tests if t != GRID_ALL) + " |",
              "|---|" + "---:|" * (len(tests) - 1)]
    for g in groups:
        v = values[values["group"] == g]
        cells = [f"{int(v[v['test'] == t]['fallen'].sum())} / {int(v[v['test'] == t]['rollouts'].sum())}"
                 for t in tests if t != GRID_ALL]
        lines.append(f"| {_md(g)} | " + " | ".join(cells) + " |")
    lines += ["", "## Head to head", "",
              "Per pair of groups A, B and test: of all pairs of their runs (S_A x S_B, not paired by run index), "
              "those where A's winner walks farther (ties count for neither), and in brackets the two-sided "
              "Mann-Whitney U p over the two groups' run means (none with one run in each). Grid cells: every "
              "pair of runs compared over the matched robot x friction cells (each the mean over the repetitions) "
              f"by a two-sided Wilcoxon signed-rank test at α = {ALPHA}: A significantly farther / B "
              "significantly farther / neither.", ""]
    if cell_note:
        lines += [f"No cell-by-cell test: {cell_note}.", ""]
    lines += ["| A | B | " + " | ".join(f"A farther, {t}" for t in tests) + " | grid cells A / B / neither |",
              "|---|---|" + "---:|" * (len(tests) + 1)]
    for a, b in itertools.combinations(groups, 2):
        mine = {r["test"]: r for r in pairs if r["a"] == a and r["b"] == b}
        cells = []
        for t in tests:
            r = mine[t]
            p = "" if r["mann_whitney_p"] is None else f" ({r['mann_whitney_p']:.2g})"
            cells.append(f"{r['wins']} / {r['pairs']}{p}")
        g = mine[GRID_ALL]
        grid = "–" if g["cells_a"] is None else f"{g['cells_a']} / {g['cells_b']} / {g['cells_neither']}"
        lines.append(f"| {_md(a)} | {_md(b)} | " + " | ".join(cells) + f" | {grid} |")
    lines += ["", "Figure: `figures/compare_distance.png` (per test and group: box over the runs' means, a dot "
              "per run; its CSV beside it). Numbers: `compare.json`, `runs.csv`."]
    return "\n".join(lines) + "\n"


def compare(specs: list[str], out: Path, force: bool = False) -> dict:
    """Everything above for the study folders `specs` (FOLDER or FOLDER=LABEL) into folder `out`:
    compare.md, compare.json, runs.csv and figures/compare_distance.{png,csv}. Returns compare.json's
    document. `out` may not hold a previous comparison unless `force`."""
    studies = parse_studies(specs)
    out = Path(out)
    previous = [n for n in OUTPUTS if (out / n).exists()]
    if previous and not force:
        raise files.FileError(f"{out} holds a comparison ({previous[0]}); it is never replaced unless you pass --force "
                              "(or choose another --out)")
    if (out / records.STUDY_FILE).is_file() or any((out / m).is_file() for m in files.RUN_MARKERS if m != "compare.json"):
        raise files.FileError(f"{out} is a run or study folder; write the comparison to another --out")
    table = load_tables(studies)
    differences = setting_differences(studies)
    same, why = same_grid_robots(table)
    cells = grid_cells(table)
    values = run_values(table, cells)
    pairs = pairwise(cells, values, same)
    with files.folder_lock(out):  # (creates the folder and proves it writable)
        files.atomic_write(out / "compare.md", render(studies, values, pairs, differences, why))
        files.atomic_write(out / "runs.csv", values.to_csv(index=False))
        plots.run_distribution(values[["test", "group", "run", "distance"]], out / "figures" / "compare_distance",
                               arm="group", ylabel="distance D (m), a winner's mean over the test")
        doc = {"studies": [{"label": lab, "folder": str(path)} for lab, path in studies],
               "differences": differences, "same_grid_robots": same, "pairs": pairs,
               "runs": values.replace({np.nan: None}).to_dict(orient="records")}
        files.write_json(out / "compare.json", doc)
    return doc
