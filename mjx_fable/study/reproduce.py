"""`mjx-fable reproduce`: the paper's whole protocol (Massi et al. 2019, Sects. 2.4 and 3) in one command.

Stages, in order; each writes its results under the output folder and records itself in `stages.json`
when it is done, so a rerun skips it (`--redo STAGE` runs that stage and every later one again):

    evolve    both evolutions, one sweep (evolution/: a resumable `mjx-fable evolve` folder)
    select    the cerebellum plugged into the best `study.select_top` adapt-after-evo individuals of each
              run, re-evaluated; the best is that run's adapt-after-evo winner (select/)
    base      both winners with the cerebellum on the nominal robot, 10 x 60 s (base/)
    dynamic   the representative robot, friction 1 -> 0 -> 0.5 (dynamic/)
    grid      the robustness grid: 15 robots x 3 frictions x 10 repetitions x 2 controllers (grid/)
    stats     two-way repeated-measures ANOVA controller x ground on the grid, per run (stats/)
    figures   Figures 5-10 as PNG + CSV (figures/)
    videos    each winner's representative base and dynamic-friction rollout as MP4, replayed from
              its trace (videos/; skipped, with the reason, where no GL backend exists)
    report    report.md: the paper's numbers beside the ones measured here, wall time per stage, machine

A killed run resumes: the evolution from its checkpoint, every later stage from its start (each is
minutes on a GPU). `--redo evolve` evolves again from generation 0; the previous evolution is moved
aside to `evolution.before-redo-<time>/` (never deleted). `--until STAGE` stops after that stage, so the simulations can run on one machine
and the analysis on another (stages.json records the machine of every stage). With `evolve.n_runs` = S > 1 every run's pair of winners goes through every test in
the same batches (paired by run index), each run gets its own ANOVA, and the report gives per test the
runs where adapt-in-evo walks farther with a sign test over the runs, and each arm's distribution over
the runs; the figures stage adds Figure 6 over the runs (a dot per run) and that distribution's figure.
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import numpy as np
import pandas as pd

from mjx_fable import actuator, budget, evolve, experiments, files, genome, physics, plots, render, robot, runfolder

from mjx_fable import study_config
from mjx_fable import config as config_lib
from mjx_fable.study import report, stats
from mjx_fable.study.records import (STAGES, STAGES_FILE, STUDY_FILE, TABLE_COLUMNS, load_stages,  # noqa: F401
                                     load_traces, read_anova, read_table, save_traces, stage_wall,
                                     write_table)  # (re-exported)

VIDEO_SIZE = (480, 352)  # px; every frame of a 60-120 s trace is rendered, so smaller than render's default

# The paper's numbers (Sect. 3, Table 3), for the report.
PAPER = {
    "base": {"adapt_in_evo": (1.72, 0.20), "adapt_after_evo": (1.48, 0.11)},
    "grid": {  # friction: (in-evo mean, std), (after-evo mean, std), stars
        0.3: ((1.69, 0.71), (0.80, 0.27), "***"),
        0.5: ((1.66, 0.45), (1.34, 0.55), "*"),
        0.95: ((1.68, 0.38), (1.28, 0.31), "***"),
    },
    "interaction": {"ddof1": 1.412, "ddof2": 19.767, "F": 4.288, "p": 0.04, "eps": 0.706, "np2": 0.234},
    "mauchly": {"chi2": 7.003, "dof": 2, "p": 0.03},
    "table3": {0.95: (0.056, 0.035), 0.5: (0.039, 0.033), 0.3: (0.044, 0.041)},  # (after, in) rad
    "dynamic": {"adapt_after_evo": (6.18, 2.25), "adapt_in_evo": (10.28, 2.40), "rmse": (0.05, 0.04)},
}


def _pick(traces: dict[str, np.ndarray], row: int) -> dict[str, np.ndarray]:
    return {k: v[row] for k, v in traces.items()}


def machine() -> dict:
    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "devices": jax.device_count(),  # over a cluster: every process's (mjx_fable.cluster)
        "cpus": os.cpu_count(),  # process 0's host
        **({"processes": jax.process_count()} if jax.process_count() > 1 else {}),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "physics_auto": physics.resolve("auto"),  # what robot.backend=auto steps with here, unsharded
    }


# ---------------------------------------------------------------------------------------------
# Stages


@dataclasses.dataclass
class Context:
    study: study_config.Study
    out: Path
    x64: bool
    log: Callable[[str], None]

    @property
    def evolution(self) -> Path:
        return self.out / "evolution"

    @property
    def n_runs(self) -> int:
        return self.study.sweep.arm("adapt_in_evo").evolve.n_runs

    def label(self, arm: str, run: int) -> str:
        return arm if self.n_runs == 1 else f"{arm}/run{run}"


class StageResult(NamedTuple):
    """What a stage hands back: its summary (stages.json's "summary") and the physics engines it stepped,
    in the order first used (its "physics"; none for the stages that simulate nothing)."""

    summary: dict
    physics: tuple[str, ...] = ()


def stage_evolve(ctx: Context) -> StageResult:
    resume = runfolder.has_checkpoint(ctx.evolution)

    def progress(done, total, rows):
        ctx.log(f"  evolution: generation {done}/{total}: " + ", ".join(
            f"{arm} best-so-far {row['best_so_far']:.3f} m" for arm, row in rows.items()))

    results = evolve.run_sweep(ctx.study.sweep, ctx.evolution, resume=resume, progress=progress, in_study=True)
    summary = {arm: {"best_distance_m": r.best_distance.tolist()} for arm, r in results.items()}
    start = max(r.resumed_at for r in results.values())
    if start:
        # The stage's wall time is this process's; the generations before the resume ran in another one, and
        # their time is in the logs (a sweep's generation wall is the one call that stepped every arm).
        first = next(iter(results.values()))
        rows = files.read_jsonl(first.out / "generations.jsonl", "log", keys=("generation", "wall_s"))
        summary["resume"] = {"resumed_at_generation": start,
                             "wall_s_before": round(sum(r["wall_s"] for r in rows if r["generation"] < start), 2)}
    return StageResult(summary, tuple(dict.fromkeys(e for r in results.values() for e in r.physics)))


def _candidates(ctx: Context, arm: str) -> tuple[list[experiments.Controller], list[dict]]:
    """Each run's `study.select_top` best distinct individuals of `arm`, best first: the run's best ever
    (best_genome.json, always a candidate, marked best_of_run) and the next best from the individuals log
    (it can lack early generations, e.g. of a run resumed by an older version). Returns (controllers,
    origins: arm, run, generation, the distance the evolution scored, best_of_run)."""
    cfg = ctx.study.sweep.arm(arm)
    folder = ctx.evolution / arm
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    k = ctx.study.study.select_top
    candidates, origin = [], []
    for run in range(ctx.n_runs):
        best_x, best_rec = experiments.load_genome(folder / "best_genome.json", gspec, run)
        best_x = np.asarray(best_x, np.float32)
        found = [(best_x, float(best_rec["distance_m"] or 0.0), None)]
        try:
            xs, dist, gens = runfolder.top_individuals(folder, run, k)
            found += [(x, float(d), int(g)) for x, d, g in zip(xs, dist, gens)]
        except FileNotFoundError:
            ctx.log(f"  select: {folder / runfolder.INDIVIDUALS_FILE} missing; run {run}'s best genome is the only candidate")
        seen = set()
        for x, d, g in sorted(found, key=lambda t: (-t[1], t[2] is None)):  # a logged twin names its generation
            if x.tobytes() in seen or len(seen) == k:
                continue
            seen.add(x.tobytes())
            candidates.append(experiments.Controller(ctx.label(arm, run), arm, run, cfg, x))
            origin.append({"arm": arm, "run": run, "generation": g, "distance_evolution_m": d,
                           "best_of_run": bool(x.tobytes() == best_x.tobytes())})
    return candidates, origin


def _winner_record(c: experiments.Controller, origin: dict, i: int, score: dict | None) -> dict:
    gspec = genome.genome_spec(evolve_pid=c.cfg.evolve.evolve_pid)
    rec = {**origin, "candidate": i, "params": genome.as_dict(gspec, np.asarray(c.x, np.float64))}
    if score is not None:
        rec.update({"distance_with_cerebellum_m": score["mean"], "distance_with_cerebellum_std_m": score["std"],
                    "rollouts": score["rollouts"], "fallen_rollouts": score["fallen"],
                    "invalid_rollouts": score["invalid"]})
    return rec


def stage_select(ctx: Context) -> StageResult:
    """Each run's winners (study.selection): "repeats" re-evaluates the best individuals of both arms with
    the cerebellum over study.select_repeats noise draws and picks fall-aware; "paper" does so for the
    adapt-after-evo arm alone, on the evolution's own robots, and takes adapt-in-evo's best as scored.
    Under "repeats" the stage also re-evaluates every run's best-ever individual of each arm with its own
    evolution's controller over the same draws: its fitness against that mean is the winner's curse."""
    st = ctx.study.study
    repeats_mode = st.selection == "repeats"
    noise = st.select_noise if repeats_mode else 0.0
    tables, winners_doc, candidates_doc, curse, engines = [], [], [], [], []
    for arm in (report.NEARER, report.FARTHER) if repeats_mode else (report.NEARER,):
        cands, origin = _candidates(ctx, arm)
        ctx.log(f"  select: {arm}: {len(cands)} candidates x {st.select_repeats} draws")
        table, _, used = experiments.reevaluate(cands, st, st.select_repeats, noise, x64=ctx.x64,
                                                max_batch=st.max_batch)
        engines += used
        fall_mode = ctx.study.sweep.arm(arm).evolve.fitness_fall
        scores = experiments.candidate_scores(table, len(cands), fall_mode)
        best = experiments.choose_winners(cands, scores)
        tables.append(table)
        winners_doc += [_winner_record(cands[best[run]], origin[best[run]], best[run], scores[best[run]])
                        for run in range(ctx.n_runs)]
        candidates_doc += [{k: v for k, v in _winner_record(c, o, i, sc).items() if k != "params"}
                           for i, (c, o, sc) in enumerate(zip(cands, origin, scores))]
        if repeats_mode:
            own = ctx.study.sweep.arm(arm).rollout.controller
            bests = [i for i, o in enumerate(origin) if o["best_of_run"]]
            if own == "pid+cerebellum":  # its evolution's controller is the test's: the same rollouts
                own_scores = [scores[i] for i in bests]
            else:
                own_table, _, used = experiments.reevaluate([cands[i] for i in bests], st, st.select_repeats, noise,
                                                            own, ctx.x64, st.max_batch, seed_offset=0)
                engines += used
                own_scores = experiments.candidate_scores(own_table, len(bests), fall_mode)
            curse += [{"arm": arm, "run": origin[i]["run"], "controller": own, "fitness_m": origin[i]["distance_evolution_m"],
                       "reevaluated_mean_m": sc["mean"], "reevaluated_std_m": sc["std"], "draws": sc["rollouts"],
                       "fallen_rollouts": sc["fallen"],
                       "curse_m": origin[i]["distance_evolution_m"] - sc["mean"]} for i, sc in zip(bests, own_scores)]
    if not repeats_mode:  # the paper: adapt-in-evo's winner is its evolution's best, as scored
        cands, origin = _candidates(ctx, report.FARTHER)
        winners_doc += [_winner_record(c, o, i, None) for i, (c, o) in enumerate(zip(cands, origin)) if o["best_of_run"]]
    table = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
    write_table(ctx.out / "select" / "table.csv", table)
    doc = {"selection": st.selection, "repeats": st.select_repeats, "noise_floor": noise, "winners": winners_doc,
           "candidates": candidates_doc}
    if curse:
        doc["curse"] = curse
    files.write_json(ctx.out / "select" / "winners.json", doc)
    keep = ("arm", "run", "candidate", "generation", "distance_evolution_m", "distance_with_cerebellum_m")
    return StageResult({"selection": st.selection,
                        "winners": [{k: w[k] for k in keep if k in w} for w in winners_doc]},
                       tuple(dict.fromkeys(engines)))


def winners(ctx: Context) -> list[experiments.Controller]:
    """Every run's two winners, adapt-after-evo then adapt-in-evo, from the selection (winners.json; one
    written before issue 25 lists adapt-after-evo's alone, and adapt-in-evo's is its best genome)."""
    path = ctx.out / "select" / "winners.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: missing (the select stage has not run)")
    doc = files.read_json(path, "selection", keys=("winners",))
    chosen = {(w.get("arm", report.NEARER), int(w["run"])): w for w in doc["winners"]}
    out = []
    for run in range(ctx.n_runs):
        for arm in (report.NEARER, report.FARTHER):
            cfg = ctx.study.sweep.arm(arm)
            gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
            if (arm, run) in chosen:
                x = genome.from_dict(gspec, chosen[(arm, run)]["params"])
            elif arm == report.FARTHER:
                x, _ = experiments.load_genome(ctx.evolution / arm / "best_genome.json", gspec, run)
            else:
                raise config_lib.ConfigError(f"{path}: no {arm} winner for run {run}; rerun with --redo select")
            out.append(experiments.Controller(ctx.label(arm, run), arm, run, cfg, np.asarray(x, np.float32)))
    return out


def budget_limits(robot_cfg: robot.RobotConfig) -> dict[str, float]:
    """The torque limits a winner's floor is computed for: one command's, the actuator's peak when it sums
    several (robot.actuator gazebo_effort), and none."""
    out = {"motor": robot.MOTOR_LIMIT}
    gain = actuator.peak_gain(robot_cfg.actuator_weights)
    if gain > 1.0:
        out["actuator_peak"] = gain * robot.MOTOR_LIMIT
    out["none"] = math.inf
    return out


def stage_budget(ctx: Context) -> StageResult:
    """Each winner's reference against the motor (mjx_fable.budget): the torque it needs in free swing and
    the tracking floor of an ideal tracker under each limit, over the base test's horizon and RMSE window."""
    st = ctx.study.study
    doc = {}
    for c in winners(ctx):
        rc = c.cfg.robot
        start = dataclasses.replace(c.cfg.rollout, duration=st.base_duration, window_start=0.0, window_end=None,
                                    rmse_window_start=None).rmse_start
        ctx.log(f"  budget: {c.label}")
        params = experiments.controller_params(c)
        doc[c.label] = budget.budget(rc, params.cpg, st.base_duration, start, budget_limits(rc),
                                     r0=c.cfg.rollout.cpg_r0)
    files.write_json(ctx.out / "budget" / "winners.json", doc)
    return StageResult({label: {"floor_swing_motor": b["floor"]["swing"]["motor"]["rmse"],
                                "floor_stance_motor": b["floor"]["stance"]["motor"]["rmse"]} for label, b in doc.items()})


def _representatives_by_controller(table: dict, traces: dict) -> dict[str, dict]:
    """Per controller (one ground): the repetition closest to its mean distance."""
    out = {}
    for c in dict.fromkeys(table["controller"].tolist()):
        idx = np.nonzero(table["controller"] == c)[0]
        row = int(idx[np.argmin(np.abs(table["distance"][idx] - np.mean(table["distance"][idx])))])
        out[c] = _pick(traces, row)
    return out


def _run_test_stage(ctx: Context, name: str, fn) -> StageResult:
    ctx.log(f"  {name}: evaluating")
    table, traces, engines = fn(winners(ctx), ctx.study.study, ctx.x64)
    write_table(ctx.out / name / "table.csv", table)
    summary = {}
    for c in dict.fromkeys(table["controller"].tolist()):
        m = table["controller"] == c
        summary[c] = {"distance_mean": float(np.mean(table["distance"][m])), "distance_std": float(np.std(table["distance"][m])),
                      "rmse_mean": float(np.mean(table["rmse"][m])), "rmse_window_mean": float(np.mean(table["rmse_window"][m])),
                      "fallen": int(np.sum(table["fallen"][m])), "invalid": int(np.sum(table["invalid"][m])),
                      "overflow": int(np.sum(table["overflow"][m])), "n_rfs_max": int(np.max(table["n_rfs_max"][m])),
                      "max_abs_u_pl": float(np.max(table["max_abs_u_pl"][m])),
                      "rollouts": int(np.sum(m))}
    if traces is not None:
        if name == "grid":
            rob, rows = experiments.representative(table)
            reps = {f"{c}|{g}": _pick(traces, r) for (c, g), r in rows.items()}
            files.write_json(ctx.out / name / "representative.json", {
                "robot": rob, "hip_damping": float(table["hip_damping"][table["robot"] == rob][0]),
                "noise_level": float(table["noise_level"][table["robot"] == rob][0]),
                "rows": {f"{c}|{g}": r for (c, g), r in rows.items()}})
        else:
            reps = _representatives_by_controller(table, traces)
        save_traces(ctx.out / name / "traces.npz", reps)
    return StageResult(summary, tuple(engines))


def test_stage(name: str) -> Callable[[Context], StageResult]:
    """The stage of the study's test `name` (experiments.STUDY_TESTS)."""
    return lambda ctx: _run_test_stage(ctx, name, experiments.STUDY_TESTS[name].run)


def test_rows(ctx: Context, test: str) -> int:
    """Rows of a test's table.csv: one per rollout of both arms' winners of every run."""
    return experiments.study_test_sizes(ctx.study.study, 2 * ctx.n_runs)[test][0]


def stage_stats(ctx: Context) -> StageResult:
    grid = read_table(ctx.out / "grid" / "table.csv", rows=test_rows(ctx, "grid"))
    out = {}
    for run in range(ctx.n_runs):
        sub = grid[grid["run"] == run]
        res = stats.rm_anova(sub, dv="distance", subject="robot", within=("arm", "ground"))
        out[f"run{run}"] = res
        files.write_json(ctx.out / "stats" / f"anova_run{run}.json", res)
        files.atomic_write(ctx.out / "stats" / f"anova_run{run}.md", stats.format_anova(res))
    return StageResult({k: {"interaction": next((r for r in v["anova"] if "*" in str(r["source"])), None)}
                        for k, v in out.items()})


def _fitness_curves(ctx: Context) -> dict[str, np.ndarray]:
    curves = {}
    for arm in study_config.STUDY_ARMS:
        rows = files.read_jsonl(ctx.evolution / arm / "generations.jsonl", "log", keys=("generation", "best_distance"))
        if ctx.n_runs > 1:
            per = np.asarray([r["best_distance_per_run"] for r in rows], np.float64)  # (G, S)
        else:
            per = np.asarray([[r["best_distance"]] for r in rows], np.float64)
        curves[arm] = np.maximum.accumulate(per, axis=0).T  # best so far, (S, G)
    return curves


def stage_figures(ctx: Context) -> StageResult:
    fig = ctx.out / "figures"
    written = []
    written += plots.fitness_curves(_fitness_curves(ctx), fig / "fitness")
    base = load_traces(ctx.out / "base" / "traces.npz")
    written += plots.tracking_error(base, fig / "fig5_tracking_error")
    written += plots.contribution_ratios(base, fig / "fig5_contribution_ratios")
    written += plots.receptive_fields(base, fig / "fig5_receptive_fields")
    written += plots.limit_cycle(base, fig / "fig5_limit_cycle")
    written += plots.com_phase(base, None, fig / "fig5_com_phase")
    grid = load_traces(ctx.out / "grid" / "traces.npz")
    grounds = list(dict.fromkeys(name.split("|", 1)[1] for name in grid))
    for g in grounds:
        tr = {name.split("|", 1)[0]: t for name, t in grid.items() if name.split("|", 1)[1] == g}
        ref = {c: base[c] for c in tr if c in base}
        tag = f"grid_mu{g}"
        written += plots.tracking_error(tr, fig / f"{tag}_tracking_error")
        written += plots.contribution_ratios(tr, fig / f"{tag}_contribution_ratios")
        written += plots.limit_cycle(tr, fig / f"{tag}_limit_cycle", reference=ref if len(ref) == len(tr) else None)
        written += plots.com_phase(tr, ref if len(ref) == len(tr) else None, fig / f"{tag}_com_phase")
    dyn = load_traces(ctx.out / "dynamic" / "traces.npz")
    ref = {c: base[c] for c in dyn if c in base}
    written += plots.tracking_error(dyn, fig / "fig10_tracking_error")
    written += plots.contribution_ratios(dyn, fig / "fig10_contribution_ratios")
    written += plots.limit_cycle(dyn, fig / "fig10_limit_cycle", reference=ref if len(ref) == len(dyn) else None)
    written += plots.com_phase(dyn, ref if len(ref) == len(dyn) else None, fig / "fig10_com_phase")
    written += plots.friction_response(dyn, fig / "fig10_friction_response")
    table = read_table(ctx.out / "grid" / "table.csv")
    for run in range(ctx.n_runs):
        sub = table[table["run"] == run]
        anova = read_anova(ctx.out, run)
        # Holm-corrected across the grounds, as report.md gives them (older stats files: the uncorrected p).
        effects = [{"ground": e["ground"], "p": e.get("p_holm", e["p"])} for e in anova["simple_effects"]]
        written += plots.grid_bars(sub, fig / f"fig6_grid_bars_run{run}", simple_effects=effects, controller="arm")
    if ctx.n_runs > 1:
        written += _run_figures(ctx, table, fig)
    return StageResult({"files": [str(Path(p).relative_to(ctx.out)) for p in written]})


def _run_figures(ctx: Context, grid, fig: Path) -> list[Path]:
    """With S > 1 runs: Figure 6 over the runs (bars: mean ± std over runs of each run's mean, dots: the
    runs, p: the sign test over runs per friction, as report.md gives it) and the winners' distances over
    the runs per test and arm (box and dots)."""
    tests = report.run_means_per_test(ctx.out, ctx.study.study.grid_frictions)
    effects = [{"ground": t.ground, "p": report.sign_test(t)["p"]} for t in tests if t.ground is not None]
    written = plots.grid_bars(grid, fig / "fig6_grid_bars", simple_effects=effects, controller="arm", robot="run",
                              points=True, title=f"{ctx.n_runs} runs per arm: bars mean ± std over runs, dots "
                              "one run's mean; p: two-sided sign test over runs")
    values = [{"test": t.name, "arm": arm, "run": int(run), "distance": float(d)}
              for t in tests for arm in (report.NEARER, report.FARTHER) for run, d in t.means[arm].items()]
    return written + plots.run_distribution(pd.DataFrame(values), fig / "runs_distance")


def stage_videos(ctx: Context) -> StageResult:
    """A video of each winner's representative rollout on the nominal robot (base) and under the friction
    change (dynamic), replayed from the saved traces (mjx_fable.render). Without a GL backend the stage
    records why and the study goes on (the report says so)."""
    st = ctx.study.study
    if not st.trace_every:
        return StageResult({"skipped": "study.trace_every is 0: no traces to replay"})
    if not st.video_runs:
        return StageResult({"skipped": "study.video_runs is 0"})
    runs = {ctx.label(arm, r) for arm in report.ARMS for r in range(min(st.video_runs, ctx.n_runs))}
    written = []
    for stage in ("base", "dynamic"):
        for label, trace in load_traces(ctx.out / stage / "traces.npz").items():
            if label not in runs:
                continue
            cfg = ctx.study.sweep.arm(label.split("/", 1)[0])
            fps = render.frame_rate(cfg.robot.control_period, st.trace_every)
            name = f"{stage}_{label.replace('/', '_')}.mp4"
            try:
                info = render.render_trace(render.render_model(cfg.robot), trace, ctx.out / "videos" / name, fps,
                                           f"{label} ({stage})", VIDEO_SIZE)
            except render.RenderError as e:
                ctx.log(f"  videos: skipped ({e})")
                return StageResult({"skipped": str(e), "files": written})
            written.append(str(Path(info["file"]).relative_to(ctx.out)))
            ctx.log(f"  videos: {written[-1]} ({info['frames']} frames at {fps:g} fps)")
    return StageResult({"files": written})


def stage_report(ctx: Context) -> StageResult:
    text = report.render(ctx, PAPER)
    files.atomic_write(ctx.out / "report.md", text)
    return StageResult({"file": "report.md"})


STAGE_FNS = {
    "evolve": stage_evolve, "select": stage_select, "budget": stage_budget,
    **{name: test_stage(name) for name in experiments.STUDY_TESTS},
    "stats": stage_stats, "figures": stage_figures, "videos": stage_videos, "report": stage_report,
}


# ---------------------------------------------------------------------------------------------


def study_for(out: Path, config: str | Path | None, overrides: list[str], scale: str | None) -> study_config.Study:
    """The study `mjx-fable reproduce --out OUT` runs: a folder that holds a study continues it at its own
    scale (a --scale that differs is refused) and with its saved settings unless a config or overrides
    are given (which must then equal them: `run` checks); else the one `config` <- `overrides` describe,
    at `scale` (default paper)."""
    saved = Path(out) / STUDY_FILE
    if not saved.is_file():
        return study_config.load_study(config, overrides, scale=scale or "paper")
    own = study_config.study_scale(saved)
    if scale is not None and scale != own:
        raise config_lib.ConfigError(f"--scale {scale}: {out} holds a {own}-scale study ({saved}); continue it "
                                     f"without --scale (or with --scale {own}), or choose another --out")
    if config is None and not overrides:
        return study_config.load_study(saved, scale=own)  # its saved settings
    return study_config.load_study(config, overrides, scale=own)


def run(study: study_config.Study, out: str | Path, redo: str | None = None, x64: bool = False,
        log: Callable[[str], None] = print, until: str | None = None) -> dict:
    """Run (or continue) the whole study in `out`, holding the folder's lock (files.folder_lock) throughout.
    A folder that holds a study continues it only with an equal study (the saved study.yaml is the
    reference); a folder that holds something else (an evolve run, a sweep) is refused; `redo` reruns
    that stage and every later one; `until` stops after that stage."""
    out = Path(out)
    for flag, value in (("--redo", redo), ("--until", until)):
        if value is not None and value not in STAGES:
            raise config_lib.ConfigError(f"{flag}: unknown stage {value!r} (stages: {', '.join(STAGES)})")
    experiments.check_study_sizes(study, x64)  # a grid too large for this machine: refused now, not after evolving
    with files.folder_lock(out):
        return _run(study, out, redo, x64, log, until)


def _run(study: study_config.Study, out: Path, redo: str | None, x64: bool, log: Callable[[str], None],
         until: str | None) -> dict:
    saved = out / STUDY_FILE
    if not saved.is_file():
        other = [m for m in files.RUN_MARKERS if (out / m).is_file()] + \
                [f"{d}/" for d in ("evolution", "select", "base", "dynamic", "grid", "stats") if (out / d).exists()]
        if other:
            raise config_lib.ConfigError(
                f"{out} holds {other[0]} but no {STUDY_FILE}: it is not a reproduce folder (an evolve run, a sweep or a "
                "comparison?); choose another --out")
    if saved.is_file():
        old = study_config.load_study(saved, scale=study_config.study_scale(saved))
        if old != study:
            raise config_lib.ConfigError(
                f"{out} holds a different study ({saved}); rerun it with the same settings (or only --out, "
                "which loads the saved ones) or choose another --out"
            )
    else:
        files.check_writable(out)
        files.atomic_write(saved, study_config.dump_study(study))
    stages = load_stages(out)
    if redo is not None:
        for s in STAGES[STAGES.index(redo):]:
            stages.pop(s, None)
        if redo == "evolve":  # the evolution starts over; the old one is moved aside (below), never deleted
            stages["evolve"] = {"done": False, "redo": True}
        # Recorded now: a run killed in the middle of the redo goes on redoing it when restarted.
        files.write_json(out / STAGES_FILE, stages)
    ctx = Context(study=study, out=out, x64=x64, log=log)
    if "machine" not in stages:
        stages["machine"] = machine()
    for name in STAGES:
        if stages.get(name, {}).get("done"):
            log(f"{name}: done ({stages[name]['wall_s']:.1f} s), skipped")
            continue
        log(f"{name}: running")
        if name == "evolve" and stages.get(name, {}).get("redo") and ctx.evolution.exists():
            kept = out / f"evolution.before-redo-{time.strftime('%Y%m%d-%H%M%S')}"
            os.replace(ctx.evolution, kept)
            log(f"  --redo evolve: the previous evolution is kept as {kept}; evolving again from generation 0")
        t0 = time.perf_counter()
        result = STAGE_FNS[name](ctx)
        wall = time.perf_counter() - t0
        stages[name] = {"done": True, "wall_s": round(wall, 2), "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                        "machine": machine(), "physics": list(result.physics), "summary": result.summary}
        files.write_json(out / STAGES_FILE, stages)
        log(f"{name}: done in {wall:.1f} s")
        if name == until:
            log(f"stopped after {name} (--until); rerun without it to go on")
            break
    return stages
