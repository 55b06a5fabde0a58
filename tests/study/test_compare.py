"""`mjx-fable compare`: two committed paper-scale studies (one run per arm, and five) side by side, every
number checked against pandas / scipy by hand from the stage tables; studies whose grids or settings
differ; the input errors, each named."""

import itertools
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
import yaml

from mjx_fable import cli
from mjx_fable.study import compare

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
S1, S5 = BENCH / "reproduce_paper_cpu_native_fidelity", BENCH / "reproduce_paper_cpu_native_s5"


def _copy_study(src: Path, dst: Path) -> Path:
    """The files compare reads (study.yaml and the three test tables), nothing else."""
    for rel in ("study.yaml", "base/table.csv", "grid/table.csv", "dynamic/table.csv"):
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / rel, dst / rel)
    return dst


def _tests(folder: Path) -> dict[str, pd.DataFrame]:
    grid = pd.read_csv(folder / "grid" / "table.csv")
    return {"base": pd.read_csv(folder / "base" / "table.csv"),
            **{f"grid μ={mu:g}": grid[grid["ground"] == mu] for mu in (0.3, 0.5, 0.95)},
            "grid, all μ": grid, "dynamic": pd.read_csv(folder / "dynamic" / "table.csv")}


def _row_cells(md: str, section: str) -> dict[str, list[str]]:
    body = md.split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in body.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| S") and not cells[0].startswith("-"):
            rows[" | ".join(cells[:2]) if section == "Head to head" else cells[0]] = cells
    return rows


def test_two_studies_side_by_side_match_pandas_and_scipy_by_hand(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli.main(["compare", f"{S1}=S1", f"{S5}=S5", "--out", str(out)]) == 0
    assert "2 studies, 4 groups" in capsys.readouterr().err
    md = (out / "compare.md").read_text()
    assert "The studies ran the same tests" in md
    per_study = {"S1": _tests(S1), "S5": _tests(S5)}
    # Each run's winner's mean distance per test, by hand.
    means = {(lab, arm, name): df[df["arm"] == arm].groupby("run")["distance"].mean()
             for lab, tests in per_study.items() for name, df in tests.items()
             for arm in ("adapt_after_evo", "adapt_in_evo")}
    runs = pd.read_csv(out / "runs.csv")
    for (lab, arm, name), m in means.items():
        mine = runs[(runs["group"] == f"{lab}: {arm}") & (runs["test"] == name)].set_index("run")["distance"]
        assert mine.sort_index().to_numpy() == pytest.approx(m.to_numpy(), rel=1e-12), (lab, arm, name)

    # The distance table: median over runs (min-max when S > 1); grid q25 from the robot x friction cells.
    dist = _row_cells(md, "Distance per test")
    names = list(per_study["S1"])
    for lab, arm in itertools.product(("S1", "S5"), ("adapt_after_evo", "adapt_in_evo")):
        cells = dist[f"{lab}: {arm}"]
        assert cells[1] == ("1" if lab == "S1" else "5")
        for name, cell in zip(names, cells[2:-1]):
            v = means[(lab, arm, name)].to_numpy()
            assert cell == (f"{v[0]:.2f}" if v.size == 1 else f"{np.median(v):.2f} ({v.min():.2f}-{v.max():.2f})")
        grid = per_study[lab]["grid, all μ"]
        q25 = [np.percentile(g.groupby(["robot", "ground"])["distance"].mean(), 25)
               for _, g in grid[grid["arm"] == arm].groupby("run")]
        assert cells[-1] == (f"{q25[0]:.2f}" if lab == "S1" else
                             f"{np.median(q25):.2f} ({min(q25):.2f}-{max(q25):.2f})")

    # Falls: fallen rollouts over all runs.
    falls = _row_cells(md, "Falls")
    for lab, arm in itertools.product(("S1", "S5"), ("adapt_after_evo", "adapt_in_evo")):
        expect = [f"{int(df[df['arm'] == arm]['fallen'].sum())} / {int((df['arm'] == arm).sum())}"
                  for name, df in per_study[lab].items() if name != "grid, all μ"]
        assert falls[f"{lab}: {arm}"][1:] == expect

    # Head to head: wins over all pairs of runs, the Mann-Whitney p, and the cell-by-cell Wilcoxon counts.
    h2h = _row_cells(md, "Head to head")
    groups = [(lab, arm) for lab in ("S1", "S5") for arm in ("adapt_after_evo", "adapt_in_evo")]
    assert len(h2h) == 6
    for (la, aa), (lb, ab) in itertools.combinations(groups, 2):
        cells = h2h[f"{la}: {aa} | {lb}: {ab}"]
        for name, cell in zip(names, cells[2:-1]):
            va, vb = means[(la, aa, name)].to_numpy(), means[(lb, ab, name)].to_numpy()
            wins = int((va[:, None] > vb[None, :]).sum())
            p = "" if va.size + vb.size == 2 else f" ({scipy.stats.mannwhitneyu(va, vb).pvalue:.2g})"
            assert cell == f"{wins} / {va.size * vb.size}{p}", (la, aa, lb, ab, name)
        ga, gb = per_study[la]["grid, all μ"], per_study[lb]["grid, all μ"]
        counts = [0, 0, 0]
        for ra, rb in itertools.product(sorted(set(ga["run"])), sorted(set(gb["run"]))):
            ca = ga[(ga["arm"] == aa) & (ga["run"] == ra)].groupby(["robot", "ground"])["distance"].mean()
            cb = gb[(gb["arm"] == ab) & (gb["run"] == rb)].groupby(["robot", "ground"])["distance"].mean()
            d = (ca - cb).to_numpy()
            p = scipy.stats.wilcoxon(d).pvalue
            counts[2 if p >= 0.05 else (0 if np.median(d) > 0 else 1)] += 1
        assert cells[-1] == " / ".join(map(str, counts))
    assert (out / "figures" / "compare_distance.png").stat().st_size > 0
    fig = pd.read_csv(out / "figures" / "compare_distance.csv")
    assert set(fig["group"]) == {f"{lab}: {arm}" for lab, arm in groups}


def test_other_robots_and_settings_are_reported_and_drop_the_cell_test(tmp_path):
    a = _copy_study(S1, tmp_path / "a")
    b = _copy_study(S1, tmp_path / "b")
    grid = pd.read_csv(b / "grid" / "table.csv")
    grid["hip_damping"] += 0.01  # another grid draw
    grid.to_csv(b / "grid" / "table.csv", index=False)
    data = yaml.safe_load((b / "study.yaml").read_text())
    data["study"]["grid_seed"] = 7
    data["study"]["max_batch"] = 123  # operational: not a difference
    (b / "study.yaml").write_text(yaml.safe_dump(data))
    doc = compare.compare([str(a), f"{b}=other"], tmp_path / "cmp")
    md = (tmp_path / "cmp" / "compare.md").read_text()
    assert doc["same_grid_robots"] is False and doc["differences"] == ["other: `study.grid_seed` = 7 (a: 0)"]
    assert "No cell-by-cell test: other's grid robots have other hip damping / noise than a's" in md
    assert all(r["cells_a"] is None for r in doc["pairs"])
    assert md.count("| – |") == 6  # every pair's grid-cell column


def test_bad_input_is_named(tmp_path, capsys):
    a = _copy_study(S1, tmp_path / "a")
    b = _copy_study(S1, tmp_path / "b")
    (b / "dynamic" / "table.csv").unlink()
    c = _copy_study(S1, tmp_path / "c")
    pd.read_csv(c / "grid" / "table.csv").drop(columns=["hip_damping"]).to_csv(c / "grid" / "table.csv", index=False)
    cases = [([str(a)], "need two or more study folders, got 1"),
             ([str(a), str(tmp_path)], f"{tmp_path}: no study.yaml: not a `mjx-fable reproduce` folder"),
             ([f"{a}=x", f"{b}=x"], "the label(s) ['x'] name more than one study"),
             ([str(a), str(b)], f"{b / 'dynamic' / 'table.csv'}: missing (its stage has not run"),
             ([str(a), str(c)], f"{c / 'grid' / 'table.csv'}: lacks the column(s) hip_damping")]
    for studies, message in cases:
        assert cli.main(["compare", *studies, "--out", str(tmp_path / "cmp")]) == 2
        assert message in capsys.readouterr().err, message
