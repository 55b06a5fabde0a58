"""`mjx-fable reproduce`: the study's config, and the whole protocol at a tiny size writing every artefact,
skipping finished stages on a rerun, redoing from a stage, and refusing a different study in its folder."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

import mjx_fable
from mjx_fable import cli, config, experiments, files
from mjx_fable import study_config
from mjx_fable.study import records, reproduce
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
    assert config.sweep_from_data(study_config.PAPER_BOTH, [], "embedded", "paper_both") == config.load_sweep(CONFIGS / "paper_both.yaml")
    s = study_config.load_study()
    assert s.scale == "paper" and s.study == study_config.StudyConfig()
    assert s.study.grid_robots == 15 and s.study.grid_frictions == (0.3, 0.5, 0.95) and s.study.grid_repeats == 10
    assert s.study.dynamic_schedule == ((0.0, 1.0), (50.0, 0.0), (100.0, 0.5))
    q = study_config.load_study(scale="quick", overrides=["evolve.n_runs=3", "study.grid_robots=5"])
    assert q.study.grid_robots == 5 and q.sweep.arm("adapt_after_evo").evolve.n_runs == 3
    assert q.sweep.arm("adapt_in_evo").rollout.duration == study_config.QUICK["rollout"]["duration"]


@pytest.mark.parametrize("overrides, match", [
    (["study.grid_window=[30,70]"], "study.grid_window"),
    (["study.grid_frictions=[0.3,0.3]"], "repeated"),
    (["study.dynamic_schedule=[[1,1.0]]"], "start at 0"),
    (["study.base_duration=60.005"], "whole number of control periods"),
    (["study.trace_every=7"], "trace_every"),
    (["study.video_runs=-1"], "study.video_runs"),
    (["study.nope=1"], "study.nope"),
    (["arms.adapt_in_evo.evolve.n_runs=2"], "same evolve.n_runs"),
    (["arms.adapt_in_evo.rollout.controller=pid"], "pid\\+cerebellum"),
    (["robot.cone=pyramidal"], "pyramidal"),
])
def test_bad_study_settings_are_named(overrides, match):
    with pytest.raises(config.ConfigError, match=match):
        study_config.load_study(overrides=overrides)


def test_bad_scale_and_stage_are_named(tmp_path):
    with pytest.raises(config.ConfigError, match="--scale"):
        study_config.load_study(scale="huge")
    with pytest.raises(config.ConfigError, match="--redo"):
        reproduce.run(study_config.load_study(), tmp_path, redo="nope")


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
    # study.selection = repeats: each arm's 2 best individuals re-evaluated over 2 draws with the cerebellum;
    # each arm's winner is its candidate of the best rank (fewest falls, then the farthest), and beside it
    # the winner's curse of each arm's best-ever individual under its own evolution's controller.
    assert winners["selection"] == "repeats" and winners["repeats"] == 2 and winners["noise_floor"] == 0.02
    assert len(winners["winners"]) == 2 and len(winners["candidates"]) == 4
    for chosen in winners["winners"]:
        mine = [c for c in winners["candidates"] if c["arm"] == chosen["arm"]]
        assert len(mine) == 2 and all(c["rollouts"] == 2 for c in mine)
        best = max(mine, key=lambda c: (c["invalid_rollouts"] == 0, -c["fallen_rollouts"], c["distance_with_cerebellum_m"]))
        assert chosen["candidate"] == best["candidate"], (chosen, mine)
    curse = {c["arm"]: c for c in winners["curse"]}
    assert curse["adapt_after_evo"]["controller"] == "pid" and curse["adapt_in_evo"]["controller"] == "pid+cerebellum"
    for arm, c in curse.items():
        logged = json.loads((out / "evolution" / arm / "best_genome.json").read_text())["runs"][0]["distance_m"]
        assert c["fitness_m"] == pytest.approx(logged) and c["curse_m"] == pytest.approx(logged - c["reevaluated_mean_m"])
    report = (out / "report.md").read_text()
    for text in ("1.72 ± 0.20", "F(1.412, 19.767) = 4.288", "0.056", "6.18 ± 2.25", "Wall time per stage",
                 "study.selection = repeats", "### The winner's curse",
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
    # One run: the ordering per test without a sign test ("n = 1"), no distribution over runs, one Figure 6.
    base = reproduce.read_table(out / "base" / "table.csv").groupby("arm")["distance"].mean()
    holds = int(base["adapt_in_evo"] > base["adapt_after_evo"])
    assert f"| base | {holds} / 1 | {1 - holds} | 0 | n = 1 |" in report
    assert "### The winners' distances" not in report and not (out / "figures" / "fig6_grid_bars.csv").exists()
    assert "series" not in bars.columns and not (out / "figures" / "runs_distance.csv").exists()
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


def _table_rows(report: str, first_cells: list[str]) -> dict[str, list[str]]:
    """The report's table rows whose first cell is one of `first_cells`, by that cell (the first such row)."""
    rows = {}
    for line in report.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] in first_cells and cells[0] not in rows:
            rows[cells[0]] = cells
    return rows


def _sign_p_by_hand(wins: int, losses: int) -> float:
    """Two-sided sign test at 1/2: twice the tail from the larger count, capped at 1 (symmetric binomial)."""
    n = wins + losses
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(max(wins, losses), n + 1)) / 2**n)


def test_tiny_study_of_three_runs_reports_the_sign_test_the_distribution_and_each_runs_anova(tmp_path, monkeypatch):
    # Rendering is another test's business (videos of 3 runs cost ~15 s here): the videos stage skips, as
    # without GL.
    monkeypatch.setattr(mjx_fable, "INVALID_MUJOCO_GL", "off-in-this-test")
    out = tmp_path / "study"
    assert cli.main(["reproduce", "--scale", "quick", "--out", str(out), *TINY, "evolve.n_runs=3"]) == 0
    report = (out / "report.md").read_text()
    assert "3 run(s) per arm (the paper had one)" in report and "Not rendered: MUJOCO_GL='off-in-this-test'" in report

    # Each test's per-run mean distance of both winners, from the stage tables (pandas, not stats.run_means).
    grid = reproduce.read_table(out / "grid" / "table.csv")
    per_test = {"base": reproduce.read_table(out / "base" / "table.csv"),
                **{f"grid μ={mu:g}": grid[grid["ground"] == mu] for mu in (0.3, 0.5, 0.95)},
                "dynamic": reproduce.read_table(out / "dynamic" / "table.csv")}
    means = {name: df.groupby(["run", "arm"])["distance"].mean().unstack("arm") for name, df in per_test.items()}
    assert all(list(m.index) == [0, 1, 2] for m in means.values())

    # 2. Per test: the runs where adapt-in-evo walks farther, the others, ties, and the sign test's p.
    assert "a tie (equal means) counts as neither" in report and "smallest possible p is 0.25" in report
    ordering = report.split("## Does the paper's ordering hold?", 1)[1].split("###", 1)[0]
    rows = _table_rows(ordering, list(means))
    assert set(rows) == set(means)
    for name, m in means.items():
        wins = int((m["adapt_in_evo"] > m["adapt_after_evo"]).sum())
        losses = int((m["adapt_in_evo"] < m["adapt_after_evo"]).sum())
        p = "– (every run ties)" if wins + losses == 0 else f"{_sign_p_by_hand(wins, losses):.3g}"
        assert rows[name] == [name, f"{wins} / 3", str(losses), str(3 - wins - losses), p], rows[name]

    # 3. Each arm's distribution over the runs per test: median, IQR, min-max (numpy by hand), and its figure.
    dist = {}
    for line in report.split("### The winners' distances over the 3 runs", 1)[1].split("##", 1)[0].splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[0] in means:
            dist[(cells[0], cells[1])] = cells[2:]
    assert len(dist) == 2 * len(means)
    runs_csv = pd.read_csv(out / "figures" / "runs_distance.csv")
    for name, m in means.items():
        for arm in ("adapt_in_evo", "adapt_after_evo"):
            v = m[arm].to_numpy()
            q25, med, q75 = np.percentile(v, [25, 50, 75])
            assert dist[(name, arm)] == [f"{med:.3f}", f"{q25:.3f}-{q75:.3f}", f"{v.min():.3f}-{v.max():.3f}"]
            mine = runs_csv[(runs_csv["test"] == name) & (runs_csv["arm"] == arm)].set_index("series")
            assert mine.loc["run"].sort_values("run")["value"].to_numpy() == pytest.approx(v, rel=1e-12)
            assert mine.loc["median", "value"] == pytest.approx(med, rel=1e-12)

    # 1. Figure 6 over the runs: every run a point (its mean over robots and repetitions at that friction),
    # the bar their mean, p the sign test at that friction; each run keeps its own Figure 6 (robots).
    bars = pd.read_csv(out / "figures" / "fig6_grid_bars.csv")
    points = bars[bars["series"] == "point"]
    assert len(points) == 3 * 2 * 3 and sorted(set(points["run"])) == [0, 1, 2]
    for _, pt in points.iterrows():
        assert pt["distance_mean"] == pytest.approx(means[f"grid μ={pt['ground']:g}"].loc[pt["run"], pt["arm"]], rel=1e-12)
    for _, bar in bars[bars["series"] == "bar"].iterrows():
        m = means[f"grid μ={bar['ground']:g}"]
        wins = int((m["adapt_in_evo"] > m["adapt_after_evo"]).sum())
        losses = int((m["adapt_in_evo"] < m["adapt_after_evo"]).sum())
        assert bar["distance_mean"] == pytest.approx(m[bar["arm"]].mean(), rel=1e-12) and bar["n_runs"] == 3
        assert bar["p"] == pytest.approx(_sign_p_by_hand(wins, losses), rel=1e-12)
    for run in range(3):
        assert (out / "figures" / f"fig6_grid_bars_run{run}.png").stat().st_size > 0

    # 4. Each run's ANOVA interaction in the report, and how many runs reach p < 0.05.
    significant = 0
    for run in range(3):
        inter = next(r for r in json.loads((out / "stats" / f"anova_run{run}.json").read_text())["anova"]
                     if r["source"] == "arm * ground")
        significant += inter["p_gg"] < 0.05
        ours = [ln for ln in report.splitlines() if ln.startswith(f"| {run} | F(")]
        assert len(ours) == 1 and f"= {inter['F']:.3f} | {reportlib._fmt_p(inter['p_gg'])} |" in ours[0], ours
    assert f"The interaction reaches p (GG) < 0.05 in {significant} / 3 run(s)" in report


def test_a_stage_that_ran_native_beside_a_gpu_names_the_host_in_the_report():
    from mjx_fable.study import report

    gpu = {"backend": "gpu", "device": "NVIDIA H200", "cpus": 16}
    assert report.stage_device({"machine": gpu, "physics": ["native"]}) == "host CPU (16 cores; NVIDIA H200 idle)"
    assert report.stage_device({"machine": gpu, "physics": ["mjx"]}) == "NVIDIA H200"
    assert report.stage_device({"machine": {"backend": "cpu", "device": "cpu"}, "physics": ["native"]}) == "cpu"
    assert report.stage_device({"machine": gpu}) == "NVIDIA H200"  # stages of older versions


@pytest.mark.parametrize("video_runs, rendered_runs", [(0, []), (1, [0]), (2, [0, 1]), (5, [0, 1, 2])])
def test_the_videos_stage_renders_the_winners_of_the_first_video_runs_runs(video_runs, rendered_runs, tmp_path,
                                                                           monkeypatch):
    """study.video_runs = V renders both arms' base and dynamic videos of runs 0 .. V-1 (all runs where
    V exceeds them) and nothing at 0; the renderer is replaced by a recorder (no GL needed)."""
    study = study_config.load_study(overrides=["evolve.n_runs=3", f"study.video_runs={video_runs}"])
    ctx = reproduce.Context(study=study, out=tmp_path, x64=False, log=lambda msg: None)
    labels = [f"{arm}/run{r}" for arm in ("adapt_in_evo", "adapt_after_evo") for r in range(3)]
    monkeypatch.setattr(reproduce, "load_traces", lambda path: {label: {} for label in labels})
    rendered = []

    def record(model, trace, path, fps, title, size):
        rendered.append(Path(path).name)
        return {"file": str(path), "frames": 1}

    monkeypatch.setattr(reproduce.render, "render_model", lambda robot_cfg: None)
    monkeypatch.setattr(reproduce.render, "render_trace", record)
    result = reproduce.stage_videos(ctx)
    expected = sorted(f"{stage}_{arm}_run{r}.mp4" for stage in ("base", "dynamic")
                      for arm in ("adapt_in_evo", "adapt_after_evo") for r in rendered_runs)
    assert sorted(rendered) == expected
    assert ("skipped" in result.summary) == (video_runs == 0)


def test_an_evolution_killed_and_resumed_counts_the_generations_before_the_resume_in_its_wall_time(tmp_path):
    study = study_config.load_study(scale="quick", overrides=[*TINY, "evolve.generations=3", "rollout.duration=0.2"])
    out = tmp_path / "study"

    def log_and_kill_after_one(line):
        if "generation 1/3" in line:
            raise Killed  # after generation 0's log line and checkpoint: the resume starts at generation 1

    with pytest.raises(Killed):
        reproduce.run(study, out, log=log_and_kill_after_one, until="evolve")
    before = json.loads((out / "stages.json").read_text()) if (out / "stages.json").exists() else {}
    assert "evolve" not in before
    reproduce.run(study, out, log=lambda line: None, until="evolve")
    stage = json.loads((out / "stages.json").read_text())["evolve"]
    rows = [json.loads(x) for x in (out / "evolution" / "adapt_after_evo" / "generations.jsonl").read_text().splitlines()]
    assert [r["generation"] for r in rows] == [0, 1, 2]
    assert stage["summary"]["resume"] == {"resumed_at_generation": 1, "wall_s_before": round(rows[0]["wall_s"], 2)}
    assert reproduce.stage_wall(stage) == pytest.approx(stage["wall_s"] + round(rows[0]["wall_s"], 2), abs=1e-9)
    assert set(stage["summary"]) == {"adapt_after_evo", "adapt_in_evo", "resume"}
    # A study that ran its evolution in one go records no resume, and its wall is the stage's own.
    fresh = {"wall_s": 3.0, "summary": {"adapt_after_evo": {}}}
    assert reproduce.stage_wall(fresh) == 3.0


def test_a_study_yaml_written_before_a_key_existed_reads_as_it_ran():
    # The committed ten-run study predates cerebellum.lwpr_inputs and study.selection: it ran with the
    # measured inputs and the paper's selection, and must read so (config.AS_IT_RAN), not as today's
    # defaults; a new study gets today's, and its dump names them, so it reads back equal.
    old = study_config.load_study(Path(__file__).resolve().parents[2] / "benchmarks" / "reproduce_paper_cpu_native_s10"
                            / "study.yaml", scale="paper")
    assert old.study.selection == "paper" and old.study.select_repeats == 1
    assert {cfg.cerebellum.lwpr_inputs for _, cfg in old.sweep.arms} == {"measured"}
    assert {cfg.cerebellum.output_ramp for _, cfg in old.sweep.arms} == {0.0}  # u_im in full from the start
    new = study_config.load_study()
    assert new.sweep.arm("adapt_in_evo").cerebellum.output_ramp == 5.0
    assert new.study.selection == "repeats" and new.sweep.arm("adapt_in_evo").cerebellum.lwpr_inputs == "desired"
    dumped = yaml.safe_load(study_config.dump_study(new))
    assert dumped["study"]["selection"] == "repeats" and dumped["arms"]["adapt_in_evo"]["cerebellum"]["lwpr_inputs"] == "desired"


def test_report_total_counts_the_generations_before_an_evolution_s_resume(tmp_path):
    """report.md's wall-time table: a resumed evolution's row and the total include the generations run
    before the resume (from the log), not only the resuming process's time."""
    ctx = reproduce.Context(study=study_config.load_study(scale="quick"), out=tmp_path, x64=False, log=lambda line: None)
    machine = {"device": "cpu", "backend": "cpu"}
    stages = {"machine": machine,
              "evolve": {"done": True, "wall_s": 10.0, "finished": "t", "machine": machine, "physics": ["native"],
                         "summary": {"resume": {"resumed_at_generation": 2, "wall_s_before": 100.0}}},
              "select": {"done": True, "wall_s": 5.0, "finished": "t", "machine": machine, "physics": ["native"],
                         "summary": {}}}
    lines = reportlib.wall_time(ctx, stages)
    assert "| evolve | 110.0 (100.0 before the resume at generation 2, from the log; 10.0 after) |" in "\n".join(lines)
    assert "| **total** | **115.0** | | | |" in lines


def test_the_stats_stage_tests_the_arm_within_each_ground(tmp_path):
    """A behavioural check of the stats stage's factors (arm, ground), which only a crash caught when
    swapped: on a grid where adapt-in-evo walks 0.5 m farther on every ground and the grounds do not differ,
    the arm's effect is huge, the ground's nil, and the simple effects are the arms compared per ground."""
    study = study_config.load_study(scale="quick")
    st = study.study
    rng = np.random.default_rng(0)
    rows = []
    for arm, extra in (("adapt_after_evo", 0.0), ("adapt_in_evo", 0.5)):
        for robot in range(st.grid_robots):
            for ground in st.grid_frictions:
                for rep in range(st.grid_repeats):
                    rows.append({"controller": arm, "arm": arm, "run": 0, "robot": robot, "ground": ground,
                                 "repetition": rep, "distance": 1.0 + 0.1 * robot + extra + rng.normal(0, 0.05),
                                 "rmse": 0.05})
    (tmp_path / "grid").mkdir()
    pd.DataFrame(rows).to_csv(tmp_path / "grid" / "table.csv", index=False)
    ctx = reproduce.Context(study=study, out=tmp_path, x64=False, log=lambda line: None)
    reproduce.stage_stats(ctx)
    res = json.loads((tmp_path / "stats" / "anova_run0.json").read_text())
    assert list(res["levels"]) == ["arm", "ground"]
    by = {r["source"]: r for r in res["anova"]}
    assert set(by) == {"arm", "ground", "arm * ground"}
    assert by["arm"]["p_unc"] < 1e-3 and by["ground"]["p_unc"] > 0.01 and by["arm"]["F"] > 100 * by["ground"]["F"]
    effects = res["simple_effects"]
    assert [e["ground"] for e in effects] == list(st.grid_frictions)
    assert all(e["mean_diff"] == pytest.approx(-0.5, abs=0.1) and e["p_holm"] < 0.01 for e in effects)


def test_every_stage_has_a_function_and_every_study_test_a_stage():
    """The stages run (records.STAGES, the order) are the ones reproduce can run (STAGE_FNS), and every
    test of experiments.STUDY_TESTS is one of them: a new test is an entry there, not a new stage by hand."""
    assert set(reproduce.STAGE_FNS) == set(records.STAGES)
    assert set(experiments.STUDY_TESTS) <= set(records.STAGES)
    assert list(experiments.study_test_sizes(study_config.StudyConfig(), 2)) == list(experiments.STUDY_TESTS)
