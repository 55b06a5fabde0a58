"""report.md of `mjx-fable reproduce`: the paper's numbers beside the ones measured, stage by stage.

Every number here is read from the stage files of the output folder (tables, stats, stages.json); the
paper's come from `reproduce.PAPER` (Massi et al. 2019, Sect. 3 and Table 3), handed in by the report
stage with its context (the study, the folder).
"""

from __future__ import annotations

import numpy as np

from mjx_fable import config as config_lib
from mjx_fable import files, robot
from mjx_fable.study import records

SIMULATING = ("evolve", "select", "base", "dynamic", "grid")  # the stages that step physics

ARMS = config_lib.STUDY_ARMS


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


def stage_device(stage: dict) -> str:
    """What a stage ran on, for the wall-time table: the machine's device, or its host CPU where the
    stage stepped native physics beside an accelerator (physics.choose)."""
    mach = stage.get("machine", {})
    device = mach.get("device", "?")
    if stage.get("physics") == ["native"] and mach.get("backend") not in (None, "cpu"):
        return f"host CPU ({mach.get('cpus', '?')} cores; {device} idle)"
    return device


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


def render(ctx, paper: dict) -> str:
    out = ctx.out
    stages = records.load_stages(out)
    m = stages.get("machine", {})
    n_runs = ctx.n_runs
    st = ctx.study.study
    lines = [
        f"# mjx-fable reproduce: {ctx.study.sweep.name} ({ctx.study.scale} scale)",
        "",
        "Massi et al. (2019) against this run. Distances in m, RMSE in rad; mean ± std (sample std).",
        f"Machine: {m.get('device', '?')} ({m.get('backend', '?')}, {m.get('cpus', '?')} CPUs, jax {m.get('jax', '?')}); "
        f"{n_runs} run(s) per arm{'' if n_runs == 1 else ' (the paper had one)'}.",
        "",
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
            lines.append(f"| {name} | {s['wall_s']:.1f} | {s['finished']} | {stage_device(s)} | {physics} |")
        elif name == "report":
            lines.append("| report | (this file) | | | |")
    total = sum(s["wall_s"] for k, s in stages.items() if k != "machine" and s.get("done"))
    lines += [f"| **total** | **{total:.1f}** | | | |", ""]

    # Evolution
    lines += ["## Evolution", "", "| arm | run | best distance (fitness, whole run) | RMSE | RMSE after learning |",
              "|---|---:|---:|---:|---:|"]
    for arm in ARMS:
        doc = files.read_json(ctx.evolution / arm / "best_genome.json", "genome file", keys=("runs",))
        for r in doc["runs"]:
            f = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
            lines.append(f"| {arm} | {r['run']} | {f(r['distance_m'])} | {f(r['rmse_rad'])} | {f(r.get('rmse_window_rad'))} |")
    sel = files.read_json(out / "select" / "winners.json", "selection", keys=("winners", "candidates"))
    lines += ["", "adapt-after-evo selection (the cerebellum added to the "
              f"{st.select_top} best individuals of each run, re-evaluated):", ""]
    lines += ["| run | candidate | generation | distance in evolution | with the cerebellum | chosen |", "|---:|---:|---:|---:|---:|---|"]
    chosen = {(w["run"], w["candidate"]) for w in sel["winners"]}
    for c in sel["candidates"]:
        mark = "yes" if (c["run"], c["candidate"]) in chosen else ""
        gen = "best ever" if c["generation"] is None else c["generation"]
        lines.append(f"| {c['run']} | {c['candidate']} | {gen} | {c['distance_evolution_m']:.3f} | "
                     f"{c['distance_with_cerebellum_m']:.3f} | {mark} |")

    # Base comparison
    base = records.read_table(out / "base" / "table.csv")
    w = st.base_window
    lines += ["", f"## Base comparison (nominal robot, {st.base_repeats} x {st.base_duration:g} s, distance {w[0]:g}-{w[1]:g} s)", "",
              "| controller | paper distance | distance | forward | RMSE | RMSE after learning | max abs u_pl (N m) | fallen |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for run in range(n_runs):
        for arm in reversed(ARMS):
            sub = base[(base["run"] == run) & (base["arm"] == arm)]
            pm, ps = paper["base"][arm]
            upl = f"{sub['max_abs_u_pl'].max():.2f}" if "max_abs_u_pl" in sub else "–"
            lines.append(f"| {ctx.label(arm, run)} | {pm:.2f} ± {ps:.2f} | {_ms(sub['distance'])} | "
                         f"{_ms(_col(sub, 'forward'))} | {_ms(sub['rmse'])} | {_ms(sub['rmse_window'])} | {upl} | "
                         f"{int(sub['fallen'].sum())} / {len(sub)} |")
    lines += ["", FORWARD_NOTE]
    lines += budget_section(ctx, base, paper)
    if st.base_noise == 0.0:
        lines += ["", "The nominal robot has no encoder noise and this simulator is deterministic, so its repetitions "
                  "are identical (std 0); Gazebo's run-to-run spread has no counterpart here (docs/decisions.md)."]

    # Grid
    grid = records.read_table(out / "grid" / "table.csv")
    w = st.grid_window
    lines += ["", f"## Robustness grid ({st.grid_robots} robots x {len(st.grid_frictions)} frictions x "
              f"{st.grid_repeats} repetitions x {st.grid_duration:g} s, distance {w[0]:g}-{w[1]:g} s)", "",
              "Mean ± std over robots of each robot's mean over its repetitions (the ANOVA's cells); forward: "
              "the same of the signed forward displacement. p: the simple effect of the controller at that "
              f"friction (paired t-test over the robots), Holm-corrected across the {len(st.grid_frictions)} frictions "
              "(`stats/anova_run<S>.md` gives the uncorrected p beside it).", "",
              "| run | friction | paper in-evo | in-evo | in-evo forward | paper after-evo | after-evo | after-evo forward "
              "| paper p | p (simple effect, Holm) |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    order_hits, order_total = 0, 0
    for run in range(n_runs):
        anova = records.read_anova(out, run)
        effects = {float(e["ground"]): e for e in anova["simple_effects"]}
        for mu in st.grid_frictions:
            pin = paper["grid"].get(float(mu))
            cin = _robot_means(grid, run, "adapt_in_evo", mu)
            caf = _robot_means(grid, run, "adapt_after_evo", mu)
            order_total += 1
            order_hits += int(np.mean(cin) > np.mean(caf))
            e = effects.get(float(mu), {})
            fin = _robot_means(grid, run, "adapt_in_evo", mu, "forward")
            faf = _robot_means(grid, run, "adapt_after_evo", mu, "forward")
            lines.append(
                f"| {run} | {mu:g} | {'–' if pin is None else f'{pin[0][0]:.2f} ± {pin[0][1]:.2f}'} | {_ms(cin)} | "
                f"{_ms(fin)} | {'–' if pin is None else f'{pin[1][0]:.2f} ± {pin[1][1]:.2f}'} | {_ms(caf)} | "
                f"{_ms(faf)} | {'–' if pin is None else pin[2]} | {_fmt_p(e.get('p_holm'))} |"
            )
    lines += ["", "### Two-way repeated-measures ANOVA, controller x ground (robots as subjects)", ""]
    pi, pm = paper["interaction"], paper["mauchly"]
    lines += ["| run | interaction F (GG df) | p (GG) | ε | partial η² | Mauchly χ² (dof), p | Shapiro-Wilk p | outliers |",
              "|---|---|---:|---:|---:|---|---:|---:|",
              f"| paper | F({pi['ddof1']}, {pi['ddof2']}) = {pi['F']} | {pi['p']} | {pi['eps']} | {pi['np2']} | "
              f"{pm['chi2']} ({pm['dof']}), {pm['p']} | normal | 0 |"]
    for run in range(n_runs):
        a = records.read_anova(out, run)
        inter = next((r for r in a["anova"] if "*" in str(r["source"])), None)
        sph = next(iter(v for k, v in a.get("sphericity", {}).items() if "*" in k), None) or \
            next(iter(a.get("sphericity", {}).values()), None)
        f = lambda v, s=".3f": "–" if v is None else format(v, s)  # noqa: E731
        if inter is None:
            lines.append(f"| {run} | – | – | – | – | – | – | – |")
            continue
        sph_text = "–" if sph is None else f"{f(sph.get('chi2'))} ({sph.get('dof')}), {_fmt_p(sph.get('p'))}"
        d1 = inter.get("ddof1_gg") or inter["ddof1"]
        d2 = inter.get("ddof2_gg") or inter["ddof2"]
        lines.append(
            f"| {run} | F({f(d1)}, {f(d2)}) = {f(inter['F'])} | {_fmt_p(inter.get('p_gg') or inter.get('p_unc'))} | "
            f"{f(inter.get('eps'))} | {f(inter.get('np2'))} | "
            f"{sph_text} | "
            f"{_fmt_p(a['normality'].get('p'))} | {len(a['outliers'])} |"
        )

    # Table 3: RMSE of the representative robot
    rep_path = out / "grid" / "representative.json"
    if rep_path.is_file():
        rep = files.read_json(rep_path, "representative", keys=("robot", "rows"))
        lines += ["", f"### Table 3: tracking RMSE of the representative robot (robot {rep['robot']}: noise "
                  f"{100 * rep['noise_level']:.1f} %, damping {rep['hip_damping']:.3f}; paper: 2 %, 0.19)", "",
                  "| friction | paper after-evo | after-evo | paper in-evo | in-evo |", "|---:|---:|---:|---:|---:|"]
        for mu in st.grid_frictions:
            p3 = paper["table3"].get(float(mu))
            vals = {}
            for arm in ARMS:
                key = f"{ctx.label(arm, 0)}|{float(mu)}"
                row = rep["rows"].get(key)
                vals[arm] = "–" if row is None else f"{grid['rmse'].iloc[row]:.3f}"
            lines.append(f"| {mu:g} | {'–' if p3 is None else p3[0]} | {vals['adapt_after_evo']} | "
                         f"{'–' if p3 is None else p3[1]} | {vals['adapt_in_evo']} |")

    # Dynamic friction
    dyn = records.read_table(out / "dynamic" / "table.csv")
    w = st.dynamic_window
    sched = " -> ".join(f"{mu:g} at {t:g} s" for t, mu in st.dynamic_schedule)
    lines += ["", f"## Dynamic friction ({sched}; {st.dynamic_repeats} x {st.dynamic_duration:g} s, distance {w[0]:g}-{w[1]:g} s)", "",
              "| controller | paper distance | distance | forward | paper RMSE | RMSE | fallen |", "|---|---:|---:|---:|---:|---:|---:|"]
    for run in range(n_runs):
        for j, arm in enumerate(ARMS):
            sub = dyn[(dyn["run"] == run) & (dyn["arm"] == arm)]
            pd_, ps = paper["dynamic"][arm]
            lines.append(f"| {ctx.label(arm, run)} | {pd_:.2f} ± {ps:.2f} | {_ms(sub['distance'])} | "
                         f"{_ms(_col(sub, 'forward'))} | {paper['dynamic']['rmse'][j]} | {_ms(sub['rmse'])} | "
                         f"{int(sub['fallen'].sum())} |")

    # Orderings across runs
    def better(df, run):
        a = df[(df["run"] == run) & (df["arm"] == "adapt_in_evo")]["distance"].mean()
        b = df[(df["run"] == run) & (df["arm"] == "adapt_after_evo")]["distance"].mean()
        return a > b

    lines += ["", "## Does the paper's ordering hold? (adapt-in-evo walks farther)", "",
              "| test | runs where it holds |", "|---|---:|",
              f"| base comparison | {sum(better(base, r) for r in range(n_runs))} / {n_runs} |",
              f"| grid, per run and friction | {order_hits} / {order_total} |",
              f"| dynamic friction | {sum(better(dyn, r) for r in range(n_runs))} / {n_runs} |",
              "", "Figures: `figures/` (PNG + the CSV behind each). Tables: `*/table.csv` (one row per rollout).", ""]
    videos = stages.get("videos", {}).get("summary", {})
    if videos.get("files"):
        lines += ["## Videos", "", "Each winner's representative rollout, replayed from its trace:", ""]
        lines += [f"- [{f}]({f})" for f in videos["files"]] + [""]
    elif videos.get("skipped"):
        lines += ["## Videos", "", f"Not rendered: {videos['skipped']}", ""]
    return "\n".join(lines)
