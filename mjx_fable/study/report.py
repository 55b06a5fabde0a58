"""report.md of `mjx-fable reproduce`: the paper's numbers beside the ones measured, stage by stage.

Every number here is read from the stage files of the output folder (tables, stats, stages.json); the
paper's come from `reproduce.PAPER` (Massi et al. 2019, Sect. 3 and Table 3), handed in by the report
stage with its context (the study, the folder).
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import numpy as np
import pandas as pd

from mjx_fable import files, robot, study_config
from mjx_fable.study import records, stats

SIMULATING = ("evolve", "select", "base", "dynamic", "grid")  # the stages that step physics

ARMS = study_config.STUDY_ARMS
FARTHER, NEARER = "adapt_in_evo", "adapt_after_evo"  # the paper's ordering: the first walks farther


def _ms(values) -> str:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return "–"
    return f"{np.mean(v):.2f} ± {np.std(v, ddof=1) if v.size > 1 else 0.0:.2f}"


def _robot_means(df, run: int, arm: str, ground, column: str = "distance") -> np.ndarray:
    sub = df[(df["run"] == run) & (df["arm"] == arm) & (df["ground"] == ground)]
    if column not in sub:  # a table written before the column existed
        return np.zeros(0)
    return sub.groupby("robot")[column].mean().to_numpy()


def _col(sub, column: str):
    """A column of a stage table, empty where a table of an older version lacks it (shown as –)."""
    return sub[column] if column in sub else np.zeros(0)


def _fmt_p(p) -> str:
    if p is None or (isinstance(p, float) and not np.isfinite(p)):
        return "–"
    return "< 0.0005" if p < 0.0005 else f"{p:.3g}"


FORWARD_NOTE = ("distance: the torso's |xy| displacement over the window (the paper's D, the fitness); forward: its "
                "signed x displacement (the robot starts facing +x; negative: it walked backwards).")


class RunPairs(NamedTuple):
    """One test's winners paired by run: `means` is indexed by run with one column per arm (each run's
    winner's mean distance over the test's rollouts, stats.run_means); `ground` is the grid's friction
    (None for the base comparison and the dynamic-friction test)."""

    name: str
    ground: float | None
    means: "pandas.DataFrame"  # (pdoc resolves a NamedTuple's annotations in typing's namespace, without pd)


def run_means_per_test(out, frictions) -> list[RunPairs]:
    """The base comparison ("base"), the grid at each friction ("grid μ=<f>", in `frictions`' order) and
    the dynamic-friction test ("dynamic"), read from the stage tables of study folder `out`."""
    grid = _paired(out / "grid" / "table.csv", by=("ground",))
    grounds = grid.index.get_level_values("ground")
    tests = [RunPairs("base", None, _paired(out / "base" / "table.csv"))]
    for mu in frictions:
        at = np.isclose(grounds, float(mu), rtol=0.0, atol=1e-12)
        if not at.any():
            raise files.FileError(f"table {out / 'grid' / 'table.csv'}: no rows at friction {mu:g} "
                                  f"(study.grid_frictions has it; the table has {sorted(set(grounds))})")
        tests.append(RunPairs(f"grid μ={float(mu):g}", float(mu), grid[at].droplevel("ground")))
    tests.append(RunPairs("dynamic", None, _paired(out / "dynamic" / "table.csv")))
    return tests


def _paired(path, by=()) -> pd.DataFrame:
    """stats.run_means of a stage table, both arms in it; a table that cannot pair them is a FileError."""
    table = records.read_table(path)
    try:
        wide = stats.run_means(table, by=by)
    except ValueError as e:
        raise files.FileError(f"table {path}: {e}") from None
    missing = [a for a in ARMS if a not in wide.columns]
    if missing:
        raise files.FileError(f"table {path}: no rows of arm(s) {', '.join(missing)} (has {list(wide.columns)})")
    return wide


def sign_test(test: RunPairs) -> dict:
    """stats.sign_test of adapt-in-evo's winners against adapt-after-evo's over the runs of one test."""
    return stats.sign_test(test.means[FARTHER], test.means[NEARER])


def _sign_p(test: dict) -> str:
    if test["n"] == 1:
        return "n = 1"
    return "– (every run ties)" if test["p"] is None else f"{test['p']:.3g}"


def ordering_section(tests: list[RunPairs], n_runs: int) -> list[str]:
    """Per test, the runs where adapt-in-evo's winner walks farther than adapt-after-evo's (paired by
    run) and the two-sided sign test over the runs (stats.sign_test; "n = 1" for a single run)."""
    lines = ["## Does the paper's ordering hold? (adapt-in-evo walks farther)", "",
             f"Per test, each run's two winners compared by their mean distance over the test's rollouts "
             f"(paired by run index; {n_runs} run(s)). p: two-sided sign test over the runs (exact binomial "
             "at 1/2); a tie (equal means) counts as neither, so the test's n is the runs that differ"
             + (". With one run there is no test (n = 1)." if n_runs == 1 else
                f"; with {n_runs} runs the smallest possible p is {2.0 ** (1 - n_runs):.3g}."), "",
             "| test | runs where adapt-in-evo walks farther | adapt-after-evo farther | ties | sign test p |",
             "|---|---:|---:|---:|---:|"]
    for test in tests:
        t = sign_test(test)
        lines.append(f"| {test.name} | {t['wins']} / {t['n']} | {t['losses']} | {t['ties']} | {_sign_p(t)} |")
    return lines


def effect_section(tests: list[RunPairs], n_runs: int) -> list[str]:
    """Per test, the effect over runs (adapt-in-evo minus adapt-after-evo, paired by run) with its 95 %
    confidence interval, the paired t-test, and the runs per arm needed for 80 % power at the observed
    effect (stats.paired_effect); empty for one run."""
    if n_runs == 1:
        return []
    lines = ["", "### The effect over runs and the power of this study", "",
             f"Per test, d = adapt-in-evo's winner's mean distance minus adapt-after-evo's, per run (paired by run "
             f"index, {n_runs} runs): its mean with the 95 % confidence interval (Student's t), the standardised "
             "effect d_z = mean / sd, the paired t-test's p, and the runs per arm a paired t-test needs for "
             f"{100 * stats.POWER:.0f} % power at alpha = {stats.ALPHA:g} (two-sided) if the true effect were the "
             "observed d_z (statsmodels' TTestPower). An observed effect of this few runs is itself uncertain: the "
             "number plans a study, it does not promise one.", "",
             f"Holm: the p's adjusted for the {len(tests)} tests of this table (the claim is tested {len(tests)} times).", "",
             "| test | mean d (m) | 95 % CI | d_z | paired t p | p (Holm) | runs per arm for 80 % power |",
             "|---|---:|---|---:|---:|---:|---:|"]
    effects = [stats.paired_effect(test.means[FARTHER], test.means[NEARER]) for test in tests]
    holm = stats.holm([e["p"] for e in effects])
    for test, e, ph in zip(tests, effects, holm):
        ci = "–" if e["ci"] is None else f"[{e['ci'][0]:+.3f}, {e['ci'][1]:+.3f}]"
        dz = "–" if e["dz"] is None else f"{e['dz']:+.2f}"
        need = (f"> {stats.MAX_PLANNED_RUNS:,}" if e["dz"] not in (None, 0.0) and e["runs_for_power"] is None
                else ("–" if e["runs_for_power"] is None else str(e["runs_for_power"])))
        lines.append(f"| {test.name} | {e['mean']:+.3f} | {ci} | {dz} | {_fmt_p(e['p'])} | {_fmt_p(ph)} | {need} |")
    return lines


def selection_section(sel: dict, st) -> list[str]:
    """How the winners were chosen (study.selection; a winners.json of before issue 25 is the paper's rule)
    and every candidate's evolution fitness beside its re-evaluated mean ± std and falls."""
    mode = sel.get("selection", "paper")
    if mode == "repeats":
        head = (f"Winners (study.selection = repeats): each run's {st.select_top} best individuals of **both** arms, "
                f"the cerebellum on, each re-evaluated over {sel.get('repeats')} encoder-noise draws (at least "
                f"{100 * sel.get('noise_floor', 0.0):g} % noise) on the evolution's robots and horizon; the winner has "
                "the fewest falls, then the highest mean distance (docs/decisions.md, \"Winners that are not luck\").")
    else:
        head = ("Winners (study.selection = paper, Sect. 3): adapt-in-evo's is its evolution's best individual as scored "
                f"(not re-evaluated); adapt-after-evo's is the best of its {st.select_top} best individuals with the "
                f"cerebellum added, re-evaluated {sel.get('repeats', st.select_repeats)} time(s) on the evolution's robots.")
    lines = ["", head, "",
             "| arm | run | candidate | generation | fitness in evolution | re-evaluated, cerebellum on | falls | chosen |",
             "|---|---:|---:|---:|---:|---:|---:|---|"]
    chosen = {(w.get("arm", NEARER), w["run"], w["candidate"]) for w in sel["winners"]}
    rows = list(sel["candidates"]) + [w for w in sel["winners"] if "distance_with_cerebellum_m" not in w]
    for c in rows:
        arm = c.get("arm", NEARER)
        mark = "yes" if (arm, c["run"], c["candidate"]) in chosen else ""
        gen = "best ever" if c["generation"] is None else c["generation"]
        if "distance_with_cerebellum_m" in c:
            std = c.get("distance_with_cerebellum_std_m")
            again = f"{c['distance_with_cerebellum_m']:.3f}" + ("" if std is None else f" ± {std:.3f}")
            falls = f"{c['fallen_rollouts']} / {c['rollouts']}" if "rollouts" in c else "–"
        else:
            again, falls = "not re-evaluated", "–"
        lines.append(f"| {arm} | {c['run']} | {c['candidate']} | {gen} | {c['distance_evolution_m']:.3f} | {again} | "
                     f"{falls} | {mark} |")
    return lines


def curse_section(sel: dict) -> list[str]:
    """The winner's curse (selection "repeats"): each run's best-ever individual's fitness against its mean
    over the re-evaluation's draws with its own evolution's controller; empty where not measured."""
    curse = sel.get("curse")
    if not curse:
        return []
    lines = ["", "### The winner's curse", "",
             "Each run's best individual is the maximum of every score its evolution drew, so its fitness overstates "
             "it. Here its fitness beside its mean ± std over the selection's draws with its own evolution's "
             "controller (adapt-after-evo: PID alone; adapt-in-evo: PID + cerebellum); curse = fitness - mean.", "",
             "| arm | run | controller | fitness | re-evaluated | falls | curse |", "|---|---:|---|---:|---:|---:|---:|"]
    for c in curse:
        lines.append(f"| {c['arm']} | {c['run']} | {c['controller']} | {c['fitness_m']:.3f} | "
                     f"{c['reevaluated_mean_m']:.3f} ± {c['reevaluated_std_m']:.3f} | {c['fallen_rollouts']} / {c['draws']} | "
                     f"{c['curse_m']:+.3f} |")
    for arm in (NEARER, FARTHER):
        mine = [c["curse_m"] for c in curse if c["arm"] == arm]
        if mine:
            lines.append(f"| {arm} | mean over {len(mine)} run(s) | | | | | {np.mean(mine):+.3f} |")
    return lines


def distribution_section(tests: list[RunPairs], n_runs: int) -> list[str]:
    """The winners' mean distances over the runs, per test and arm (stats.run_summary); empty for one run."""
    if n_runs == 1:
        return []
    lines = ["", f"### The winners' distances over the {n_runs} runs", "",
             "Per test and arm, the distribution over runs of each run's winner's mean distance (m); quartiles by "
             "linear interpolation. Figure: `figures/runs_distance.png` (box: quartiles, whiskers: min-max, "
             "dots: runs); Figure 6 over runs: `figures/fig6_grid_bars.png` (bars: mean ± std over runs, dots: "
             "runs, p: the sign test above).", "",
             "| test | arm | median | IQR (q25-q75) | min-max |", "|---|---|---:|---:|---:|"]
    for test in tests:
        for arm in (FARTHER, NEARER):
            d = stats.run_summary(test.means[arm])
            lines.append(f"| {test.name} | {arm} | {d['median']:.3f} | {d['q25']:.3f}-{d['q75']:.3f} | "
                         f"{d['min']:.3f}-{d['max']:.3f} |")
    return lines


def stage_device(stage: dict) -> str:
    """What a stage ran on, for the wall-time table: the machine's device, or its host CPU where the
    stage stepped native physics beside an accelerator (physics.choose)."""
    mach = stage.get("machine", {})
    device = mach.get("device", "?")
    if stage.get("physics") == ["native"] and mach.get("backend") not in (None, "cpu"):
        device = f"host CPU ({mach.get('cpus', '?')} cores; {device} idle)"
    return device + (f" x {mach['processes']} processes" if mach.get("processes", 1) > 1 else "")


def budget_section(ctx, base, paper: dict) -> list[str]:
    """Each winner's base-test RMSE after learning beside the floor of its reference (reproduce's budget
    stage, mjx_fable.budget); empty for a study whose budget stage has not run."""
    path = ctx.out / "budget" / "winners.json"
    if not path.is_file():
        return []
    doc = files.read_json(path, "torque budget")
    lo, hi = min(min(v) for v in paper["table3"].values()), max(max(v) for v in paper["table3"].values())
    limit = f"{robot.MOTOR_LIMIT:g} N m"  # one command's
    lines = ["", "### Tracking against the torque budget", "",
             "The floor is the RMSE after learning of an ideal tracker (the reference's exact inverse dynamics "
             "plus a stiff PD, recomputed every physics step) held to the limit, in the air (torso held up) and "
             "on the floor: the scale of what the limit costs this reference, not a strict bound (a controller "
             "that anticipates saturation can beat it). The share of time the reference needs more than "
             f"{limit} is the hard fact (mjx_fable.budget; docs/fidelity.md). The paper's Table 3 reports "
             f"{lo:.3f}-{hi:.3f} rad.", "",
             f"| controller | RMSE after learning | floor in the air, {limit} | floor on the floor, {limit} | "
             f"time the reference needs > {limit} (air, legs' mean) | floor with no limit (air) |",
             "|---|---:|---:|---:|---:|---:|"]
    for label, b in doc.items():
        if not isinstance(b, dict):  # format_version
            continue
        sub = base[base["controller"] == label]
        rmse = _ms(sub["rmse_window"]) if len(sub) else "–"
        above = np.mean(b["swing"]["above"]["motor"])
        lines.append(f"| {label} | {rmse} | {b['floor']['swing']['motor']['rmse']:.3f} | "
                     f"{b['floor']['stance']['motor']['rmse']:.3f} | {100 * above:.1f} % | "
                     f"{b['floor']['swing']['none']['rmse']:.4f} |")
    return lines


def wall_time(ctx, stages: dict) -> list[str]:
    """report.md's wall time per stage (stages.json's records) and their total; an evolution resumed from
    a checkpoint counts its generations before the resume (records.stage_wall)."""
    st = ctx.study.study
    lines = [
        "## Wall time per stage",
        "",
        "| stage | wall s | finished | device | physics |",
        "|---|---:|---|---|---|",
    ]
    arm = ctx.study.sweep.arms[0][1]
    backend = arm.robot.backend
    for name in records.STAGES:
        s = stages.get(name)
        if s and s.get("done"):
            mach = s["machine"]
            physics = backend if backend != "auto" else mach.get("physics_auto", "?")
            if backend == "auto" and (st.shard if name != "evolve" else arm.evolve.shard):
                physics = "mjx"  # a sharded run steps MJX
            if s.get("physics"):  # what the stage recorded it chose (stages of older versions lack it)
                physics = ", ".join(s["physics"])
            if name not in SIMULATING:
                physics = ""
            wall = f"{records.stage_wall(s):.1f}"
            resumed = (s.get("summary") or {}).get("resume")
            if resumed:
                wall += (f" ({resumed['wall_s_before']:.1f} before the resume at generation "
                         f"{resumed['resumed_at_generation']}, from the log; {s['wall_s']:.1f} after)")
            lines.append(f"| {name} | {wall} | {s['finished']} | {stage_device(s)} | {physics} |")
        elif name == "report":
            lines.append("| report | (this file) | | | |")
    total = sum(records.stage_wall(s) for k, s in stages.items() if k != "machine" and s.get("done"))
    lines += [f"| **total** | **{total:.1f}** | | | |", ""]
    return lines


class Inputs:
    """What the report's sections read, each file once, when a section first asks for it."""

    def __init__(self, ctx, paper: dict):
        self.ctx, self.paper, self.out = ctx, paper, ctx.out
        self.st, self.n_runs = ctx.study.study, ctx.n_runs
        self.stages = records.load_stages(ctx.out)

    @functools.cached_property
    def selection(self) -> dict:
        return files.read_json(self.out / "select" / "winners.json", "selection", keys=("winners", "candidates"))

    @functools.cached_property
    def base(self):
        return records.read_table(self.out / "base" / "table.csv")

    @functools.cached_property
    def grid(self):
        return records.read_table(self.out / "grid" / "table.csv")

    @functools.cached_property
    def dynamic(self):
        return records.read_table(self.out / "dynamic" / "table.csv")

    @functools.cached_property
    def tests(self) -> list[RunPairs]:
        return run_means_per_test(self.out, self.st.grid_frictions)


def header_section(r: Inputs) -> list[str]:
    m = r.stages.get("machine", {})
    procs = f"; {m['processes']} processes" if m.get("processes", 1) > 1 else ""  # over a cluster (mjx_fable.cluster)
    return [
        f"# mjx-fable reproduce: {r.ctx.study.sweep.name} ({r.ctx.study.scale} scale)",
        "",
        "Massi et al. (2019) against this run. Distances in m, RMSE in rad; mean ± std (sample std).",
        f"Machine: {m.get('device', '?')} ({m.get('backend', '?')}, {m.get('cpus', '?')} CPUs, jax {m.get('jax', '?')}"
        f"{procs}); "
        f"{r.n_runs} run(s) per arm{'' if r.n_runs == 1 else ' (the paper had one)'}.",
        "",
    ]


def evolution_section(r: Inputs) -> list[str]:
    lines = ["## Evolution", "", "| arm | run | best distance (fitness, whole run) | RMSE | RMSE after learning |",
             "|---|---:|---:|---:|---:|"]
    for arm in ARMS:
        doc = files.read_json(r.ctx.evolution / arm / "best_genome.json", "genome file", keys=("runs",))
        for run in doc["runs"]:
            f = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
            lines.append(f"| {arm} | {run['run']} | {f(run['distance_m'])} | {f(run['rmse_rad'])} | "
                         f"{f(run.get('rmse_window_rad'))} |")
    return lines


def base_section(r: Inputs) -> list[str]:
    st, base, paper = r.st, r.base, r.paper
    w = st.base_window
    lines = ["", f"## Base comparison (nominal robot, {st.base_repeats} x {st.base_duration:g} s, distance {w[0]:g}-{w[1]:g} s)", "",
             "| controller | paper distance | distance | forward | RMSE | RMSE after learning | max abs u_pl (N m) | fallen |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for run in range(r.n_runs):
        for arm in reversed(ARMS):
            sub = base[(base["run"] == run) & (base["arm"] == arm)]
            pm, ps = paper["base"][arm]
            upl = f"{sub['max_abs_u_pl'].max():.2f}" if "max_abs_u_pl" in sub else "–"
            lines.append(f"| {r.ctx.label(arm, run)} | {pm:.2f} ± {ps:.2f} | {_ms(sub['distance'])} | "
                         f"{_ms(_col(sub, 'forward'))} | {_ms(sub['rmse'])} | {_ms(sub['rmse_window'])} | {upl} | "
                         f"{int(sub['fallen'].sum())} / {len(sub)} |")
    return lines + ["", FORWARD_NOTE]


def base_noise_section(r: Inputs) -> list[str]:
    if r.st.base_noise != 0.0:
        return []
    return ["", "The nominal robot has no encoder noise and this simulator is deterministic, so its repetitions "
            "are identical (std 0); Gazebo's run-to-run spread has no counterpart here (docs/decisions.md)."]


def grid_section(r: Inputs) -> list[str]:
    st, grid, paper = r.st, r.grid, r.paper
    w = st.grid_window
    lines = ["", f"## Robustness grid ({st.grid_robots} robots x {len(st.grid_frictions)} frictions x "
             f"{st.grid_repeats} repetitions x {st.grid_duration:g} s, distance {w[0]:g}-{w[1]:g} s)", "",
             "Mean ± std over robots of each robot's mean over its repetitions (the ANOVA's cells); forward: "
             "the same of the signed forward displacement. p: the simple effect of the controller at that "
             f"friction (paired t-test over the robots), Holm-corrected across the {len(st.grid_frictions)} frictions "
             "(`stats/anova_run<S>.md` gives the uncorrected p beside it).", "",
             "| run | friction | paper in-evo | in-evo | in-evo forward | paper after-evo | after-evo | after-evo forward "
             "| paper p | p (simple effect, Holm) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for run in range(r.n_runs):
        anova = records.read_anova(r.out, run)
        effects = {float(e["ground"]): e for e in anova["simple_effects"]}
        for mu in st.grid_frictions:
            pin = paper["grid"].get(float(mu))
            cin = _robot_means(grid, run, "adapt_in_evo", mu)
            caf = _robot_means(grid, run, "adapt_after_evo", mu)
            e = effects.get(float(mu), {})
            fin = _robot_means(grid, run, "adapt_in_evo", mu, "forward")
            faf = _robot_means(grid, run, "adapt_after_evo", mu, "forward")
            lines.append(
                f"| {run} | {mu:g} | {'–' if pin is None else f'{pin[0][0]:.2f} ± {pin[0][1]:.2f}'} | {_ms(cin)} | "
                f"{_ms(fin)} | {'–' if pin is None else f'{pin[1][0]:.2f} ± {pin[1][1]:.2f}'} | {_ms(caf)} | "
                f"{_ms(faf)} | {'–' if pin is None else pin[2]} | {_fmt_p(e.get('p_holm'))} |"
            )
    return lines


def anova_section(r: Inputs) -> list[str]:
    lines = ["", "### Two-way repeated-measures ANOVA, controller x ground (robots as subjects)", ""]
    pi, pm = r.paper["interaction"], r.paper["mauchly"]
    lines += ["| run | interaction F (GG df) | p (GG) | ε | partial η² | Mauchly χ² (dof), p | Shapiro-Wilk p | outliers |",
              "|---|---|---:|---:|---:|---|---:|---:|",
              f"| paper | F({pi['ddof1']}, {pi['ddof2']}) = {pi['F']} | {pi['p']} | {pi['eps']} | {pi['np2']} | "
              f"{pm['chi2']} ({pm['dof']}), {pm['p']} | normal | 0 |"]
    significant = 0
    for run in range(r.n_runs):
        a = records.read_anova(r.out, run)
        inter = stats.interaction(a)
        sph = next(iter(v for k, v in a.get("sphericity", {}).items() if "*" in k), None) or \
            next(iter(a.get("sphericity", {}).values()), None)
        f = lambda v, s=".3f": "–" if v is None else format(v, s)  # noqa: E731
        if inter is None:
            lines.append(f"| {run} | – | – | – | – | – | – | – |")
            continue
        sph_text = "–" if sph is None else f"{f(sph.get('chi2'))} ({sph.get('dof')}), {_fmt_p(sph.get('p'))}"
        d1 = inter.get("ddof1_gg") or inter["ddof1"]
        d2 = inter.get("ddof2_gg") or inter["ddof2"]
        p_inter = stats.effect_p(inter)
        significant += int(p_inter is not None and p_inter < stats.ALPHA)
        lines.append(
            f"| {run} | F({f(d1)}, {f(d2)}) = {f(inter['F'])} | {_fmt_p(p_inter)} | "
            f"{f(inter.get('eps'))} | {f(inter.get('np2'))} | "
            f"{sph_text} | "
            f"{_fmt_p(a['normality'].get('p'))} | {len(a['outliers'])} |"
        )
    n_runs = r.n_runs
    return lines + ["", f"The interaction reaches p (GG) < {stats.ALPHA:g} in {significant} / {n_runs} run(s) "
                    f"(each run's ANOVA in full: `stats/anova_run<S>.md`, S = 0{'' if n_runs == 1 else f'-{n_runs - 1}'})."]


def table3_section(r: Inputs) -> list[str]:
    """Table 3: the tracking RMSE of the representative robot (empty before the grid stage wrote it)."""
    rep_path = r.out / "grid" / "representative.json"
    if not rep_path.is_file():
        return []
    rep = files.read_json(rep_path, "representative", keys=("robot", "rows"))
    lines = ["", f"### Table 3: tracking RMSE of the representative robot (robot {rep['robot']}: noise "
             f"{100 * rep['noise_level']:.1f} %, damping {rep['hip_damping']:.3f}; paper: 2 %, 0.19)", "",
             "| friction | paper after-evo | after-evo | paper in-evo | in-evo |", "|---:|---:|---:|---:|---:|"]
    for mu in r.st.grid_frictions:
        p3 = r.paper["table3"].get(float(mu))
        vals = {}
        for arm in ARMS:
            row = rep["rows"].get(f"{r.ctx.label(arm, 0)}|{float(mu)}")
            vals[arm] = "–" if row is None else f"{r.grid['rmse'].iloc[row]:.3f}"
        lines.append(f"| {mu:g} | {'–' if p3 is None else p3[0]} | {vals['adapt_after_evo']} | "
                     f"{'–' if p3 is None else p3[1]} | {vals['adapt_in_evo']} |")
    return lines


def dynamic_section(r: Inputs) -> list[str]:
    st, dyn, paper = r.st, r.dynamic, r.paper
    w = st.dynamic_window
    sched = " -> ".join(f"{mu:g} at {t:g} s" for t, mu in st.dynamic_schedule)
    lines = ["", f"## Dynamic friction ({sched}; {st.dynamic_repeats} x {st.dynamic_duration:g} s, distance {w[0]:g}-{w[1]:g} s)", "",
             "| controller | paper distance | distance | forward | paper RMSE | RMSE | fallen |", "|---|---:|---:|---:|---:|---:|---:|"]
    for run in range(r.n_runs):
        for j, arm in enumerate(ARMS):
            sub = dyn[(dyn["run"] == run) & (dyn["arm"] == arm)]
            pd_, ps = paper["dynamic"][arm]
            lines.append(f"| {r.ctx.label(arm, run)} | {pd_:.2f} ± {ps:.2f} | {_ms(sub['distance'])} | "
                         f"{_ms(_col(sub, 'forward'))} | {paper['dynamic']['rmse'][j]} | {_ms(sub['rmse'])} | "
                         f"{int(sub['fallen'].sum())} |")
    return lines


def claim_section(r: Inputs) -> list[str]:
    """The paper's claim over the runs: the orderings, the effect with its power, the distributions."""
    return ["", *ordering_section(r.tests, r.n_runs), *effect_section(r.tests, r.n_runs),
            *distribution_section(r.tests, r.n_runs),
            "", "Figures: `figures/` (PNG + the CSV behind each). Tables: `*/table.csv` (one row per rollout).", ""]


def videos_section(r: Inputs) -> list[str]:
    videos = r.stages.get("videos", {}).get("summary", {})
    if videos.get("files"):
        return ["## Videos", "", "Each winner's representative rollout, replayed from its trace:", "",
                *[f"- [{f}]({f})" for f in videos["files"]], ""]
    if videos.get("skipped"):
        return ["## Videos", "", f"Not rendered: {videos['skipped']}", ""]
    return []


# report.md, top to bottom: a new statistic or table is a `*_section(Inputs) -> lines` function and one
# entry here (its statistic in study/stats.py).
SECTIONS: tuple[Callable[[Inputs], list[str]], ...] = (
    header_section,
    lambda r: wall_time(r.ctx, r.stages),
    evolution_section,
    lambda r: selection_section(r.selection, r.st),
    lambda r: curse_section(r.selection),
    base_section,
    lambda r: budget_section(r.ctx, r.base, r.paper),
    base_noise_section,
    grid_section,
    anova_section,
    table3_section,
    dynamic_section,
    claim_section,
    videos_section,
)


def render(ctx, paper: dict) -> str:
    r = Inputs(ctx, paper)
    return "\n".join(line for section in SECTIONS for line in section(r))
