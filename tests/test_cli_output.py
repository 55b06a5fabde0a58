"""What the commands print and write besides their results: evolve's closing summary and fitness figure
(checked against the individuals log), the signed forward displacement beside the distance in evaluate's
table, full-width tables and one line per progress event outside a terminal, "wrote PATH" lines, and the
help texts."""

import argparse
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from _stubs import bowl, stub_problem
from mjx_fable import bench, cli, cluster, experiments, robot, study_config
from mjx_fable.cli import commands
from mjx_fable import problem as problem_lib
from mjx_fable.study import reproduce

ROOT = Path(__file__).resolve().parents[1]
GENOME = ROOT / "benchmarks" / "evolve_default_cpu"
STUB = ["name=stub", "rollout.duration=0.2", "evolve.generations=4", "evolve.population=5"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _walking_bowl(params, p, v, key):
    """The bowl stub shifted to positive distances (a walk's distance is never negative)."""
    d, invalid = bowl(params, p, v, key)
    return d + 10.0, invalid


@pytest.fixture
def stub_physics(monkeypatch):
    real = problem_lib.build_problem
    monkeypatch.setattr(problem_lib, "build_problem", lambda cfg: stub_problem(real(cfg), _walking_bowl))
    monkeypatch.setenv("COLUMNS", "80")  # what rich assumes outside a terminal


def _cells(line: str) -> list[str]:
    line = line.strip().replace("┃", "│")  # header cells are drawn with ┃
    return [c.strip() for c in line.strip("│").split("│")]


def _rows(text: str) -> list[list[str]]:
    return [_cells(ln) for ln in text.splitlines() if ln.startswith("│")]


def _population_scores(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Each run's best and mean score per generation, (S, G), straight from individuals.jsonl."""
    d = np.asarray([json.loads(ln)["distance"] for ln in (folder / "individuals.jsonl").read_text().splitlines()])
    return d.max(axis=2).T, d.mean(axis=2).T  # d: (G, S, P)


def test_evolve_ends_with_the_best_of_every_run_a_fitness_figure_and_wrote_lines(stub_physics, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["evolve", "--out", str(out), *STUB, "evolve.n_runs=3"]) == 0
    cap = capsys.readouterr()
    best, mean = _population_scores(out)
    # fitness.csv: the numbers drawn, each run's best and mean of its population per generation.
    fig = pd.read_csv(out / "fitness.csv")
    np.testing.assert_allclose(fig.pivot(index="run", columns="generation", values="best").to_numpy(), best, atol=1e-12)
    np.testing.assert_allclose(fig.pivot(index="run", columns="generation", values="mean").to_numpy(), mean, atol=1e-12)
    logged = np.asarray([json.loads(ln)["best_distance_per_run"] for ln in (out / "generations.jsonl").read_text().splitlines()]).T
    np.testing.assert_allclose(best, logged, atol=1e-5)  # the log rounds to 5 decimals
    assert (out / "fitness.png").read_bytes()[:8] == PNG_MAGIC
    # The summary: per run its best distance and the generation that scored it first.
    rows = _rows(cap.out)
    assert [r[0] for r in rows] == ["0", "1", "2"]
    genome = json.loads((out / "best_genome.json").read_text())["runs"]
    for r, row in enumerate(rows):
        assert row[1] == f"{best[r].max():.3f}" and row[2] == str(int(np.argmax(best[r]))), (row, best[r])
        assert genome[r]["distance_m"] == pytest.approx(best[r].max(), rel=1e-6)
    # Piped: one line per generation, never cut or wrapped; the command ends with what it wrote.
    progress = [ln for ln in cap.err.splitlines() if "best-so-far" in ln]
    assert len(progress) == 4 and all(re.fullmatch(r"gen +\d+ .*invalid \d+ +\d+\.\d s", ln) for ln in progress), progress
    assert "…" not in cap.out + cap.err
    wrote = [f"wrote {out / f}" for f in ("config.yaml", "generations.jsonl", "individuals.jsonl", "best_genome.json",
                                          "fitness.png", "fitness.csv", "checkpoint.npz")]
    assert cap.err.rstrip().splitlines()[-len(wrote):] == wrote


def test_a_sweep_draws_one_figure_per_arm_and_compares_the_arms(stub_physics, tmp_path, capsys):
    out = tmp_path / "sweep"
    assert cli.main(["evolve", "--config", str(ROOT / "configs" / "paper_both.yaml"), "--out", str(out), *STUB[1:],
                     "evolve.n_runs=2"]) == 0
    cap = capsys.readouterr()
    compared = _rows(cap.out.split("arms compared")[1])
    assert [r[0] for r in compared] == ["adapt_after_evo", "adapt_in_evo"]
    for arm, row in zip(("adapt_after_evo", "adapt_in_evo"), compared):
        assert (out / arm / "fitness.png").read_bytes()[:8] == PNG_MAGIC
        best, _ = _population_scores(out / arm)
        per_run = best.max(axis=1)
        r = int(np.argmax(per_run))
        assert row[1:] == ["2", f"{per_run.max():.3f}", f"{np.median(per_run):.3f}", f"{per_run.min():.3f}", str(r),
                           str(int(np.argmax(best[r])))], row
    assert f"wrote {out / 'sweep.yaml'}" in cap.err and f"wrote {out / 'adapt_in_evo' / 'fitness.png'}" in cap.err


def test_evaluate_shows_the_signed_forward_displacement_beside_the_distance(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "60")
    res_file = tmp_path / "e.json"
    assert cli.main(["evaluate", str(GENOME), "rollout.duration=0.2", "--damping", "0.1,0.2", "--friction", "0.3,1.0",
                     "--json", str(res_file)]) == 0
    cap = capsys.readouterr()
    res = json.loads(res_file.read_text())
    header = next(ln for ln in cap.out.splitlines() if "distance m" in ln)
    assert _cells(header)[3:5] == ["distance m", "forward m"] and "invalid" in header
    rows = _rows(cap.out)
    assert len(rows) == len(res["rows"]) == 4
    for cells, row in zip(rows, res["rows"]):
        assert cells[3] == f"{row['distance_mean']:.3f} ± {row['distance_std']:.3f}"
        assert cells[4] == f"{row['forward_mean']:+.3f} ± {row['forward_std']:.3f}"
        assert abs(row["forward_mean"]) <= row["distance_mean"] + 1e-9  # |x displacement| <= |xy displacement|
    assert "…" not in cap.out
    assert "evaluated 4 rollouts" in cap.err and cap.err.rstrip().splitlines()[-1] == f"wrote {res_file}"


def test_help_names_what_each_option_does():
    parser = cli.build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    for name, sp in subs.items():
        for a in sp._actions:
            assert a.help, f"{name} {a.option_strings or a.dest} has no help"
    acts = {name: {a.dest: a for a in sp._actions} for name, sp in subs.items()}
    for name in ("evaluate", "render"):  # their config is the run's own, their overrides are no evolve keys
        assert "config.yaml" in acts[name]["config"].help
        assert "(default: the embedded paper config)" not in acts[name]["config"].help
        assert "evolve." not in acts[name]["overrides"].help and "robot." in acts[name]["overrides"].help
    assert "study.grid_robots" in acts["evaluate"]["overrides"].help and "rollout." in acts["evaluate"]["overrides"].help
    # The stages outside the study's tests are named in --redo's help (the tests' own come from the registry,
    # experiments.STUDY_TESTS, and an unknown name is refused with the list: tests/test_hardening.py).
    assert all(stage in acts["reproduce"]["redo"].help for stage in reproduce.STAGES if stage not in experiments.STUDY_TESTS)
    # The light parser's copies of its owners' facts (cli imports none of the stack) agree with them.
    assert cli.SCALES == study_config.SCALES and cli.BENCH_PARTS == bench.PARTS
    assert cli.NOMINAL_DAMPING == robot.NOMINAL_DAMPING and acts["render"]["damping"].default == robot.NOMINAL_DAMPING
    assert acts["bench"]["part"].choices == [*bench.PARTS, "all"]
    # The simulating commands take the cluster options, each with its way on after a lost process; the ones
    # process 0 leads are the rest of them (commands.LED).
    simulating = {name for name, a in acts.items() if "coordinator" in a}
    assert simulating == set(cli.RESUME) == {"evolve", *commands.LED} and cli.RESUME["evolve"] == cluster.RESUME_HINT
    assert ".gif" in acts["render"]["out"].help and "12.5" in acts["render"]["out"].help
