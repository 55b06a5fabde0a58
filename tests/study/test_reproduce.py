"""`mjx-fable reproduce`: the study's config, and the whole protocol at a tiny size writing every artefact,
skipping finished stages on a rerun, redoing from a stage, and refusing a different study in its folder."""

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from mjx_fable import cli, config, files
from mjx_fable.study import reproduce
from mjx_fable.study import report as reportlib

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

# `--scale quick` shrunk further so the whole protocol runs in about a minute of compute: every test
# after the evolution has the same 0.5 s horizon, trace and chunk of 4 rollouts, so the selection, base
# comparison and grid share one compiled program (the dynamic test, with 3 friction segments, has another).
TINY = [
    "evolve.generations=2", "evolve.population=4", "rollout.duration=0.5", "cerebellum.max_rfs=8",
    "study.select_top=2", "study.select_repeats=2", "study.max_batch=4",
    "study.base_repeats=2", "study.base_duration=0.5", "study.base_window=[0.2,0.5]",
    "study.grid_robots=3", "study.grid_repeats=2", "study.grid_duration=0.5", "study.grid_window=[0.2,0.5]",
    "study.dynamic_repeats=2", "study.dynamic_duration=0.5", "study.dynamic_window=[0.2,0.5]",
    "study.dynamic_schedule=[[0,1.0],[0.2,0.0],[0.36,0.5]]", "study.trace_every=5",
]


def test_embedded_paper_sweep_is_configs_paper_both():
    assert config.sweep_from_data(config.PAPER_BOTH, [], "embedded", "paper_both") == config.load_sweep(CONFIGS / "paper_both.yaml")
    s = config.load_study()
    assert s.scale == "paper" and s.study == config.StudyConfig()
    assert s.study.grid_robots == 15 and s.study.grid_frictions == (0.3, 0.5, 0.95) and s.study.grid_repeats == 10
    assert s.study.dynamic_schedule == ((0.0, 1.0), (50.0, 0.0), (100.0, 0.5))
    q = config.load_study(scale="quick", overrides=["evolve.n_runs=3", "study.grid_robots=5"])
    assert q.study.grid_robots == 5 and q.sweep.arm("adapt_after_evo").evolve.n_runs == 3
    assert q.sweep.arm("adapt_in_evo").rollout.duration == config.QUICK["rollout"]["duration"]


@pytest.mark.parametrize("overrides, match", [
    (["study.grid_window=[30,70]"], "study.grid_window"),
    (["study.grid_frictions=[0.3,0.3]"], "repeated"),
    (["study.dynamic_schedule=[[1,1.0]]"], "start at 0"),
    (["study.base_duration=60.005"], "whole number of control periods"),
    (["study.trace_every=7"], "trace_every"),
    (["study.nope=1"], "study.nope"),
    (["arms.adapt_in_evo.evolve.n_runs=2"], "same evolve.n_runs"),
    (["arms.adapt_in_evo.rollout.controller=pid"], "pid\\+cerebellum"),
    (["robot.cone=pyramidal"], "pyramidal"),
])
def test_bad_study_settings_are_named(overrides, match):
    with pytest.raises(config.ConfigError, match=match):
        config.load_study(overrides=overrides)


def test_bad_scale_and_stage_are_named(tmp_path):
    with pytest.raises(config.ConfigError, match="--scale"):
        config.load_study(scale="huge")
    with pytest.raises(config.ConfigError, match="--redo"):
        reproduce.run(config.load_study(), tmp_path, redo="nope")


def _holm(p):
    """Holm's step-down adjustment, by hand: the k-th smallest p times (m - k), made non-decreasing, capped at 1."""
    p = np.asarray(p, np.float64)
    adjusted, running = np.empty_like(p), 0.0
    for k, i in enumerate(np.argsort(p)):
        running = max(running, min(1.0, (len(p) - k) * p[i]))
        adjusted[i] = running
    return adjusted


class Killed(BaseException):
    """SIGKILL, in-process (see test_faults.py)."""


def _kill():
    raise Killed


def test_tiny_reproduce_writes_everything_skips_done_stages_and_redoes(tmp_path, capsys, monkeypatch):
    out = tmp_path / "study"
    args = ["reproduce", "--scale", "quick", "--out", str(out), *TINY]
    assert cli.main(args + ["--until", "base"]) == 0
    stages = json.loads((out / "stages.json").read_text())
    assert [s for s in reproduce.STAGES if s in stages] == ["evolve", "select", "budget", "base"]
    assert cli.main(["reproduce", "--out", str(out)]) == 0  # continues from the saved study.yaml
    stages = json.loads((out / "stages.json").read_text())
    assert all(stages[s]["done"] for s in reproduce.STAGES)
    # Each stage records the physics it stepped (auto on this CPU: native), the analysis stages none.
    assert all(stages[s]["physics"] == ["native"] for s in ("evolve", "select", "base", "grid", "dynamic"))
    assert stages["stats"]["physics"] == [] and stages["report"]["physics"] == []
    log = capsys.readouterr().err
    assert "evolve: done" in log and "skipped" in log
    assert log.rstrip().splitlines()[-1] == f"wrote {out / 'report.md'}" and f"wrote {out / 'grid'}/" in log

    for f in ("study.yaml", "report.md", "select/table.csv", "select/winners.json", "base/table.csv",
              "base/traces.npz", "grid/table.csv", "grid/traces.npz", "grid/representative.json",
              "dynamic/table.csv", "dynamic/traces.npz", "stats/anova_run0.json", "stats/anova_run0.md",
              "evolution/adapt_after_evo/individuals.jsonl", "evolution/adapt_in_evo/best_genome.json",
              "videos/base_adapt_in_evo.mp4", "videos/dynamic_adapt_after_evo.mp4"):
        assert (out / f).is_file(), f
    for fig in ("fitness", "fig5_tracking_error", "fig5_contribution_ratios", "fig5_limit_cycle", "fig5_com_phase",
                "fig6_grid_bars_run0", "fig10_friction_response", "grid_mu0.3_limit_cycle"):
        for ext in (".png", ".csv"):
            assert (out / "figures" / (fig + ext)).stat().st_size > 0, fig + ext
    grid = reproduce.read_table(out / "grid" / "table.csv")
    assert len(grid) == 2 * 3 * 3 * 2 and set(grid["arm"]) == {"adapt_after_evo", "adapt_in_evo"}
    winners = json.loads((out / "select" / "winners.json").read_text())
    assert len(winners["winners"]) == 1 and len(winners["candidates"]) == 2
    chosen = winners["winners"][0]
    assert chosen["distance_with_cerebellum_m"] == max(c["distance_with_cerebellum_m"] for c in winners["candidates"])
    report = (out / "report.md").read_text()
    for text in ("1.72 ± 0.20", "F(1.412, 19.767) = 4.288", "0.056", "6.18 ± 2.25", "Wall time per stage",
                 "[videos/base_adapt_after_evo.mp4](videos/base_adapt_after_evo.mp4)"):
        assert text in report, text
    # Every simulating stage names the physics it stepped: auto is native MuJoCo on this CPU.
    evolve_row = next(line for line in report.splitlines() if line.startswith("| evolve |"))
    assert evolve_row.rstrip().endswith("| native |"), evolve_row
    anova = json.loads((out / "stats" / "anova_run0.json").read_text())
    assert anova["n_subjects"] == 3 and len(anova["simple_effects"]) == 3
    # The grid's p per friction is the simple effect's Holm-corrected p (by hand from the uncorrected ones),
    # in the report and in Figure 6, and the report says so; forward stands beside distance.
    holm = dict(zip((float(e["ground"]) for e in anova["simple_effects"]), _holm([e["p"] for e in anova["simple_effects"]])))
    rows = [ln.split("|") for ln in report.splitlines() if ln.startswith("| 0 | 0.3 |") or ln.startswith("| 0 | 0.5 |")
            or ln.startswith("| 0 | 0.95 |")]
    assert len(rows) == 3 and "p (simple effect, Holm)" in report and "Holm-corrected across the 3 frictions" in report
    for cells in rows:
        assert cells[-2].strip() == reportlib._fmt_p(holm[float(cells[2])]), cells
    bars = pd.read_csv(out / "figures" / "fig6_grid_bars_run0.csv")
    for g, p in zip(bars["ground"], bars["p"]):
        assert p == pytest.approx(holm[float(g)], rel=1e-9), (g, p)
    assert "| controller | paper distance | distance | forward | RMSE |" in report
    assert "| controller | paper distance | distance | forward | paper RMSE |" in report
    assert "| in-evo forward |" in report and "| after-evo forward |" in report

    # A rerun skips every stage and rewrites nothing.
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert cli.main(["reproduce", "--out", str(out)]) == 0
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before
    assert "wrote" not in capsys.readouterr().err  # and says it wrote nothing
    # --redo stats reruns stats, figures and report only.
    assert cli.main(["reproduce", "--out", str(out), "--redo", "stats"]) == 0
    after = json.loads((out / "stages.json").read_text())
    for s in ("evolve", "select", "base", "dynamic", "grid"):
        assert after[s] == stages[s], s
    assert after["stats"]["finished"] >= stages["stats"]["finished"]
    assert (out / "report.md").stat().st_mtime_ns > before[out / "report.md"]
    # A kill in the middle of a redo (while writing the statistics) leaves the redo recorded as
    # unfinished; the next run finishes it, with the same results.
    anova_before = (out / "stats" / "anova_run0.json").read_bytes()
    monkeypatch.setattr(files, "_kill", _kill)
    monkeypatch.setenv(files.FAULT_ENV, "anova_run0:partial")
    files._fault_counts.clear()
    with pytest.raises(Killed):
        cli.main(["reproduce", "--out", str(out), "--redo", "stats"])
    monkeypatch.delenv(files.FAULT_ENV)
    assert not {"stats", "figures", "videos", "report"} & set(json.loads((out / "stages.json").read_text()))
    assert cli.main(["reproduce", "--out", str(out)]) == 0
    assert all(json.loads((out / "stages.json").read_text())[s]["done"] for s in reproduce.STAGES)
    assert (out / "stats" / "anova_run0.json").read_bytes() == anova_before
    assert not list(out.rglob("*.tmp"))
    # The folder holds this study: a different one is refused, naming the file.
    assert cli.main(args + ["study.grid_robots=4"]) == 2
    assert "holds a different study" in capsys.readouterr().err
    saved = yaml.safe_load((out / "study.yaml").read_text())
    assert saved["scale"] == "quick" and saved["study"]["grid_robots"] == 3

    # `mjx-fable evaluate --experiment` runs one test on one saved genome (the same program as the grid's).
    csv = tmp_path / "grid.csv"
    study_args = [a for a in TINY if a.startswith("study.")]
    assert cli.main(["evaluate", str(out / "evolution" / "adapt_in_evo"), *study_args, "--experiment", "grid",
                     "--csv", str(csv)]) == 0
    one = reproduce.read_table(csv)
    assert len(one) == 3 * 3 * 2 and set(one["ground"]) == {0.3, 0.5, 0.95}
    # Named by the genome's arm and run, not the config's name; progress per chunk of 4; what it wrote.
    assert set(one["controller"]) == {"adapt_in_evo/run0"} and set(one["arm"]) == {"adapt_in_evo"}
    err = capsys.readouterr().err
    assert [ln.split("(")[0].strip() for ln in err.splitlines() if re.match(r"^ +\d+/18 rollouts \(", ln)] == \
        [f"{n}/18 rollouts" for n in (4, 8, 12, 16, 18)], err
    assert err.rstrip().splitlines()[-1] == f"wrote {csv}"
    assert cli.main(["evaluate", str(out / "evolution" / "adapt_in_evo"), "study.nope=1", "--experiment", "grid"]) == 2


def test_a_stage_that_ran_native_beside_a_gpu_names_the_host_in_the_report():
    from mjx_fable.study import report

    gpu = {"backend": "gpu", "device": "NVIDIA H200", "cpus": 16}
    assert report.stage_device({"machine": gpu, "physics": ["native"]}) == "host CPU (16 cores; NVIDIA H200 idle)"
    assert report.stage_device({"machine": gpu, "physics": ["mjx"]}) == "NVIDIA H200"
    assert report.stage_device({"machine": {"backend": "cpu", "device": "cpu"}, "physics": ["native"]}) == "cpu"
    assert report.stage_device({"machine": gpu}) == "NVIDIA H200"  # stages of older versions
