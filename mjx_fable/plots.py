"""The paper's figures (Massi et al. 2019, Figs. 5-10) from traces, grid tables and evolution logs.

Every function draws one figure and writes two files next to each other: `<stem>.png` (150 dpi) and
`<stem>.csv`, the exact numbers plotted in long (tidy) form with a header, so that a figure can be
checked or redrawn without rerunning anything. Each returns `[png_path, csv_path]`.

Drawing uses `matplotlib.figure.Figure` objects with an explicit Agg canvas and never pyplot, so
importing this module neither selects nor changes the backend of a user who already chose one
(a notebook, a GUI).

A trace is a mapping (or a `rollout.Trace`) of numpy-convertible arrays over N decimated records:
t (N,) s; theta_ref, q (N, 4) rad; torque, u_fb, u_lwpr, u_pl (N, 4) N m; share (N, 3); n_rfs (N, 4);
com_z (N,) m; com_vz (N,) m/s; friction (N,); xy (N, 2) m. Each function needs only the keys it
draws. A batched trace (leading batch axes) must be indexed to one rollout first. Non-finite values
(an exploded rollout) are drawn as gaps and written to the CSV as they are (empty cells).

Panels are one per controller, in the order of the `traces` dict; a label such as "adapt_in_evo" is
shown as "adapt-in-evo" (the paper's spelling) and written to the CSV unchanged.
"""

from __future__ import annotations

import io
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator

from mjx_fable import files
from mjx_fable.robot import LEGS, N_LEGS

DPI = 150
PANEL_SIZE = (4.2, 3.2)  # inches per panel
LEG_LABELS = tuple(f"leg {i + 1} ({name.upper()})" for i, name in enumerate(LEGS))
# Trailing shape of each trace field; the leading axis is the record axis N, shared with `t`.
TRACE_FIELDS = {
    "t": (),
    "theta_ref": (N_LEGS,),
    "q": (N_LEGS,),
    "torque": (N_LEGS,),
    "u_fb": (N_LEGS,),
    "u_lwpr": (N_LEGS,),
    "u_pl": (N_LEGS,),
    "share": (3,),
    "n_rfs": (N_LEGS,),
    "com_z": (),
    "com_vz": (),
    "friction": (),
    "xy": (2,),
}
MODULES = ("u_fb", "u_lwpr", "u_pl")  # column order of `share`
MODULE_LABELS = {"u_fb": "u_fb (PID)", "u_lwpr": "u_lwpr (LWPR, Eq. 7)", "u_pl": "u_pl (Purkinje, Eq. 8)"}
MODULE_COLORS = {"u_fb": "tab:blue", "u_lwpr": "tab:orange", "u_pl": "tab:green"}
REF_COLOR = "tab:pink"  # the CPG's reference, as in the paper's Figs. 5, 7-10 (C, G)
UNPERTURBED_COLOR = "0.55"  # grey: the same controller's unperturbed run
TIME_CMAP = "viridis"
STAR_LEVELS = ((0.001, "***"), (0.01, "**"), (0.05, "*"))


# ---------------------------------------------------------------------------------------------- figures


def tracking_error(traces: dict[str, dict], stem) -> list[Path]:
    """Fig. 5A/E: position error |theta_ref - q| (rad) over the 4 legs vs time: the mean, and the band
    between the 10 % and 90 % quantiles (linear interpolation between the legs' sorted errors), which
    stays inside the legs' range, so never below 0 (a ± 1 std band of an absolute error can).

    One panel per controller, shared y. std is the population std over the legs (ddof = 0), in the CSV only.
    CSV columns: controller, t_s, error_mean_rad, error_q10_rad, error_q90_rad, error_std_rad.
    """
    tr = _check_traces(traces, ("t", "theta_ref", "q"))
    fig, axes = _panels(len(tr), sharey=True)
    frames = []
    for ax, (label, d) in zip(axes, tr.items()):
        err = np.abs(d["theta_ref"] - d["q"])
        mean, std = np.mean(err, axis=1), np.std(err, axis=1)
        q10, q90 = np.quantile(err, [0.1, 0.9], axis=1)
        ok = np.isfinite(q10) & np.isfinite(q90)
        ax.fill_between(d["t"], q10, q90, where=ok, color="tab:blue", alpha=0.3, lw=0,
                        label="10–90 % of legs")
        ax.plot(d["t"], mean, color="tab:blue", lw=1.0, label="mean over legs")
        _titled(ax, label, "time (s)", "position error |θ_ref − q| (rad)")
        frames.append(pd.DataFrame({"controller": label, "t_s": d["t"], "error_mean_rad": mean,
                                    "error_q10_rad": q10, "error_q90_rad": q90, "error_std_rad": std}))
    axes[0].legend(loc="upper right", fontsize="small")
    return _save(fig, frames, stem)


def contribution_ratios(traces: dict[str, dict], stem) -> list[Path]:
    """Fig. 5B/F: contribution ratios of u_fb, u_lwpr and u_pl vs time (`Trace.share`).

    A ratio is sum |u_i| / sum_j |u_j| over the legs and the steps of each record's block (rollout.py).
    CSV columns: controller, t_s, module (u_fb | u_lwpr | u_pl), share.
    """
    tr = _check_traces(traces, ("t", "share"))
    fig, axes = _panels(len(tr), sharey=True)
    frames = []
    for ax, (label, d) in zip(axes, tr.items()):
        for j, module in enumerate(MODULES):
            ax.plot(d["t"], d["share"][:, j], color=MODULE_COLORS[module], lw=1.0, label=MODULE_LABELS[module])
            frames.append(pd.DataFrame({"controller": label, "t_s": d["t"], "module": module,
                                        "share": d["share"][:, j]}))
        ax.set_ylim(-0.02, 1.02)
        _titled(ax, label, "time (s)", "contribution ratio (–)")
    axes[0].legend(loc="best", fontsize="small")
    return _save(fig, frames, stem)


def receptive_fields(traces: dict[str, dict], stem) -> list[Path]:
    """Number of LWPR receptive fields per leg vs time, one panel per controller (zeros under `pid`).

    CSV columns: controller, t_s, leg (1-4, Table 1 order), leg_name, n_rfs.
    """
    tr = _check_traces(traces, ("t", "n_rfs"))
    fig, axes = _panels(len(tr), sharey=True)
    frames = []
    for ax, (label, d) in zip(axes, tr.items()):
        for i in range(N_LEGS):
            ax.plot(d["t"], d["n_rfs"][:, i], lw=1.0, color=f"C{i}", label=LEG_LABELS[i])
            frames.append(pd.DataFrame({"controller": label, "t_s": d["t"], "leg": i + 1, "leg_name": LEGS[i],
                                        "n_rfs": d["n_rfs"][:, i]}))
        _titled(ax, label, "time (s)", "receptive fields (count)")
    axes[0].legend(loc="best", fontsize="small")
    return _save(fig, frames, stem)


def limit_cycle(traces: dict[str, dict], stem, legs=(0, 1), *, reference: dict[str, dict] | None = None) -> list[Path]:
    """Figs. 5, 7-10 (C, G): angle of one leg against another's, actual (q) vs reference (theta_ref).

    legs: two distinct 0-based leg indices (default legs 1 and 2 of the paper). The actual path is
    coloured by time; theta_ref is drawn in pink. `reference` (optional, same keys as `traces`): the
    unperturbed runs, whose q is drawn in grey (the paper's red).
    CSV columns: controller, source (trace | reference), signal (q | theta_ref), t_s,
    leg<a>_rad, leg<b>_rad (a, b = 1-based leg numbers).
    """
    a, b = _check_legs(legs)
    tr = _check_traces(traces, ("t", "theta_ref", "q"))
    ref = _check_reference(reference, tr, ("t", "q"))
    col_a, col_b = f"leg{a + 1}_rad", f"leg{b + 1}_rad"
    fig, axes = _panels(len(tr), sharex=True, sharey=True, colorbar=True)
    norm = _time_norm(tr)
    frames = []
    for ax, (label, d) in zip(axes, tr.items()):
        if ref is not None:
            r = ref[label]
            ax.plot(r["q"][:, a], r["q"][:, b], color=UNPERTURBED_COLOR, lw=0.8, zorder=1)
            frames.append(pd.DataFrame({"controller": label, "source": "reference", "signal": "q", "t_s": r["t"],
                                        col_a: r["q"][:, a], col_b: r["q"][:, b]}))
        ax.plot(d["theta_ref"][:, a], d["theta_ref"][:, b], color=REF_COLOR, lw=1.6, zorder=2)
        mappable = _time_line(ax, d["q"][:, a], d["q"][:, b], d["t"], norm)
        for signal in ("theta_ref", "q"):
            frames.append(pd.DataFrame({"controller": label, "source": "trace", "signal": signal, "t_s": d["t"],
                                        col_a: d[signal][:, a], col_b: d[signal][:, b]}))
        _titled(ax, label, f"{LEG_LABELS[a]} angle (rad)", f"{LEG_LABELS[b]} angle (rad)")
    handles = [Line2D([], [], color=mappable.cmap(0.6), lw=1.0, label="actual q (colour: time)"),
               Line2D([], [], color=REF_COLOR, lw=1.6, label="reference θ_ref")]
    if ref is not None:
        handles.append(Line2D([], [], color=UNPERTURBED_COLOR, lw=0.8, label="unperturbed q"))
    axes[0].legend(handles=handles, loc="best", fontsize="small")
    fig.colorbar(mappable, ax=list(axes), label="time (s)")
    return _save(fig, frames, stem)


def com_phase(traces: dict[str, dict], reference: dict[str, dict] | None, stem) -> list[Path]:
    """Figs. 5, 7-10 (D, H): torso (CoM) height vs vertical speed, coloured by time.

    reference: None, or the unperturbed runs under the same keys as `traces`, drawn in grey.
    CSV columns: controller, source (trace | reference), t_s, com_z_m, com_vz_m_s.
    """
    tr = _check_traces(traces, ("t", "com_z", "com_vz"))
    ref = _check_reference(reference, tr, ("t", "com_z", "com_vz"))
    fig, axes = _panels(len(tr), sharex=True, sharey=True, colorbar=True)
    norm = _time_norm(tr)
    frames = []
    for ax, (label, d) in zip(axes, tr.items()):
        if ref is not None:
            r = ref[label]
            ax.plot(r["com_z"], r["com_vz"], color=UNPERTURBED_COLOR, lw=0.8, zorder=1)
            frames.append(pd.DataFrame({"controller": label, "source": "reference", "t_s": r["t"],
                                        "com_z_m": r["com_z"], "com_vz_m_s": r["com_vz"]}))
        mappable = _time_line(ax, d["com_z"], d["com_vz"], d["t"], norm)
        frames.append(pd.DataFrame({"controller": label, "source": "trace", "t_s": d["t"],
                                    "com_z_m": d["com_z"], "com_vz_m_s": d["com_vz"]}))
        _titled(ax, label, "CoM height (m)", "CoM vertical speed (m/s)")
    handles = [Line2D([], [], color=mappable.cmap(0.6), lw=1.0, label="run (colour: time)")]
    if ref is not None:
        handles.append(Line2D([], [], color=UNPERTURBED_COLOR, lw=0.8, label="unperturbed"))
    axes[0].legend(handles=handles, loc="best", fontsize="small")
    fig.colorbar(mappable, ax=list(axes), label="time (s)")
    return _save(fig, frames, stem)


def friction_response(traces: dict[str, dict], stem) -> list[Path]:
    """Fig. 10's dynamic-friction test: forward position xy[:, 0] (m) and, on a twin axis, the ground
    friction, vs time; one panel per controller.

    CSV columns: controller, t_s, x_m, friction.
    """
    tr = _check_traces(traces, ("t", "xy", "friction"))
    fig, axes = _panels(len(tr), sharey=True)
    twins = []
    frames = []
    for k, (ax, (label, d)) in enumerate(zip(axes, tr.items())):
        line = ax.plot(d["t"], d["xy"][:, 0], color=f"C{k}", lw=1.2, label="forward position x")[0]
        twin = ax.twinx()
        if twins:
            twin.sharey(twins[0])
        twins.append(twin)
        step = twin.plot(d["t"], d["friction"], color="0.4", ls="--", lw=1.0, drawstyle="steps-post",
                         label="ground friction")[0]
        twin.set_ylabel("ground friction coefficient (–)")
        _titled(ax, label, "time (s)", "forward position x (m)")
        ax.legend(handles=[line, step], loc="lower right", fontsize="small")
        frames.append(pd.DataFrame({"controller": label, "t_s": d["t"], "x_m": d["xy"][:, 0],
                                    "friction": d["friction"]}))
    return _save(fig, frames, stem)


def grid_bars(table, stem, simple_effects=None, dv="distance", controller="controller", ground="ground", *,
              robot="robot", ylabel: str | None = None, points: bool = False, title: str = "") -> list[Path]:
    """Fig. 6: `dv` per ground (x groups) and controller (bars), mean +- std over robots.

    table: a DataFrame, or a dict of equal-length 1-D arrays, in long form with one row per trial and
    columns `robot`, `controller`, `ground`, `dv` (and maybe a repeat column, which is averaged over).
    Each robot's repeats are averaged first (one cell mean per robot, ground, controller); the bar is
    the mean of those cell means and the error bar their sample std (ddof = 1; none for one robot). A
    non-finite trial makes its robot's cell mean, and so the bar, NaN (not drawn). Grounds are ordered
    numerically if numeric, else by first appearance; controllers by first appearance.
    simple_effects: None, or a list of {"ground": g, "p": p} (one per ground at most), the p-value of
    the controller effect at ground g; drawn as stars above the group (see `stars`).
    robot: the column of the unit the bar is a statistic over ("run" for the study's winners over its
    evolutions: each run's mean over its robots and repetitions is one unit).
    points: also draw each unit's cell mean as a dot over its bar (spread across the bar's width in the
    units' order of appearance).
    title: a line above the figure (e.g. what the units and the p-values are).
    CSV columns: <ground>, <controller>, n_<robot>s, n_trials, <dv>_mean, <dv>_std, p, stars
    (p and stars empty where no simple effect was given); with points, two more, series ("bar" or
    "point") and <robot> (the unit of a point row, whose <dv>_mean is that unit's cell mean and
    n_<robot>s is 1; empty for a bar row).
    """
    df = _check_table(table, (robot, controller, ground, dv), dv)
    grounds = _ordered(df[ground])
    controllers = list(pd.unique(df[controller]))
    effects = _check_effects(simple_effects, grounds)

    n_units = f"n_{robot}s"
    rows, dots, unit_means = [], [], []
    for g in grounds:
        for c in controllers:
            cell = df[(df[ground] == g) & (df[controller] == c)]
            units = cell.groupby(robot, sort=False)[dv]
            per_unit = np.array([np.mean(v.to_numpy(float)) for _, v in units])
            n = per_unit.size
            mean = float(np.mean(per_unit)) if n else math.nan
            std = float(np.std(per_unit, ddof=1)) if n > 1 else math.nan
            p = effects.get(_key(g))
            rows.append({ground: g, controller: c, n_units: n, "n_trials": len(cell), f"{dv}_mean": mean,
                         f"{dv}_std": std, "p": math.nan if p is None else p,
                         "stars": "" if p is None else stars(p)})
            unit_means.append(per_unit)
            dots += [{ground: g, controller: c, n_units: 1, "n_trials": len(v), f"{dv}_mean": m, f"{dv}_std": math.nan,
                      "p": math.nan, "stars": "", "series": "point", robot: unit}
                     for (unit, v), m in zip(units, per_unit)]
    out = pd.DataFrame(rows)

    fig = _figure((max(4.5, 1.2 + 0.7 * len(grounds) * len(controllers)), 3.6))
    ax = fig.add_subplot()
    width = 0.8 / len(controllers)
    x0 = np.arange(len(grounds), dtype=float)
    means = out[f"{dv}_mean"].to_numpy().reshape(len(grounds), len(controllers))
    stds = out[f"{dv}_std"].to_numpy().reshape(len(grounds), len(controllers))
    reach = np.where(np.isfinite(stds), means + stds, means)  # the highest ink of each bar, for the stars
    for j, c in enumerate(controllers):
        xs = x0 + (j - (len(controllers) - 1) / 2) * width
        ax.bar(xs, np.nan_to_num(means[:, j], nan=0.0), width * 0.95, color=f"C{j}", label=_display(c),
               edgecolor="black", linewidth=0.5)  # a NaN bar is drawn flat (absent); its CSV row says NaN
        ax.errorbar(xs, means[:, j], yerr=np.where(np.isfinite(stds[:, j]), stds[:, j], 0.0), fmt="none",
                    ecolor="black", capsize=3, lw=0.8)
        for i in range(len(grounds) if points else 0):
            ys = unit_means[i * len(controllers) + j]
            spread = np.linspace(-0.25, 0.25, ys.size) * width if ys.size > 1 else np.zeros(ys.size)
            ax.scatter(xs[i] + spread, ys, s=14, color="white", edgecolors="black", linewidths=0.7, zorder=3,
                       label=f"one {robot}" if (i, j) == (0, 0) else None)
            if np.isfinite(ys).any():
                reach[i, j] = np.fmax(reach[i, j], np.nanmax(ys))
    top = np.nanmax(reach) if np.isfinite(reach).any() else 1.0
    pad = 0.05 * (abs(top) if top else 1.0)
    for i, g in enumerate(grounds):
        p = effects.get(_key(g))
        if p is None:
            continue
        y = (np.nanmax(reach[i]) if np.isfinite(reach[i]).any() else top) + pad
        half = 0.4 - width / 2
        ax.plot([x0[i] - half, x0[i] - half, x0[i] + half, x0[i] + half], [y - pad / 3, y, y, y - pad / 3],
                color="black", lw=0.8)
        ax.text(x0[i], y, stars(p), ha="center", va="bottom", fontsize="medium")
        ax.text(x0[i], y + 1.8 * pad, _p_text(p), ha="center", va="bottom", fontsize="x-small")
    if effects:
        ax.set_ylim(top=max(ax.get_ylim()[1], top + 6 * pad))
    numeric = pd.api.types.is_numeric_dtype(df[ground])
    ax.set_xticks(x0, [f"{g:g}" if numeric else str(g) for g in grounds])
    ax.set_xlabel("ground friction coefficient (–)" if numeric else str(ground))
    default_label = "distance covered D (m)" if dv == "distance" else str(dv)
    ax.set_ylabel(default_label if ylabel is None else ylabel)
    # Above the axes, so that it never covers a bar, an error bar or a p-value.
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(controllers) + points, fontsize="small",
              frameon=False)
    if title:
        fig.suptitle(title, fontsize="small")
    if points:
        out = pd.concat([out.assign(series="bar", **{robot: pd.NA}), pd.DataFrame(dots)], ignore_index=True)
    return _save(fig, [out], stem)


def run_distribution(values, stem, dv="distance", test="test", arm="arm", run="run", *,
                     ylabel: str | None = None) -> list[Path]:
    """The winners' `dv` over the runs (evolve.n_runs > 1): per test (x groups) and arm (boxes), a box
    over the quartiles with the median as a line and whiskers to the min and max, and every run as a dot.

    values: a DataFrame or a dict of equal-length 1-D arrays, one row per test, arm and run (e.g. each
    run's winner's mean distance in that test). Tests and arms in order of first appearance. Quartiles
    by linear interpolation (numpy's default), over the finite values of a box (a NaN run is left out
    of its box and drawn nowhere; its CSV row says NaN).
    CSV columns: <test>, <arm>, series (run | median | q25 | q75 | min | max), <run> (the run of a "run"
    row, empty otherwise), value.
    """
    df = _check_table(values, (test, arm, run, dv), dv)
    dup = df.duplicated([test, arm, run])
    if dup.any():
        first = ", ".join(f"{c}={_plain(df[dup].iloc[0][c])!r}" for c in (test, arm, run))
        raise ValueError(f"values: {int(dup.sum())} repeated row(s) for one {test}, {arm} and {run}, the first "
                         f"{first} (one value per run)")
    tests, arms = list(pd.unique(df[test])), list(pd.unique(df[arm]))
    fig = _figure((max(4.5, 1.2 + 0.6 * len(tests) * len(arms)), 3.6))
    ax = fig.add_subplot()
    width = 0.8 / len(arms)
    x0 = np.arange(len(tests), dtype=float)
    frames = []
    for j, a in enumerate(arms):
        xs = x0 + (j - (len(arms) - 1) / 2) * width
        boxes, positions = [], []
        for i, t in enumerate(tests):
            cell = df[(df[test] == t) & (df[arm] == a)]
            v = cell[dv].to_numpy(float)
            fin = v[np.isfinite(v)]
            frames.append(pd.DataFrame({test: t, arm: a, "series": "run", run: cell[run].to_numpy(), "value": v}))
            if fin.size == 0:
                continue
            q25, med, q75 = np.percentile(fin, [25.0, 50.0, 75.0])
            box = {"med": med, "q1": q25, "q3": q75, "whislo": float(np.min(fin)), "whishi": float(np.max(fin))}
            frames.append(pd.DataFrame({test: t, arm: a, "series": ["median", "q25", "q75", "min", "max"], run: pd.NA,
                                        "value": [med, q25, q75, box["whislo"], box["whishi"]]}))
            boxes.append(box)
            positions.append(xs[i])
            spread = np.linspace(-0.2, 0.2, v.size) * width if v.size > 1 else np.zeros(v.size)
            ax.scatter(xs[i] + spread, v, s=14, color="white", edgecolors="black", linewidths=0.7, zorder=3,
                       label="one run" if (i, j) == (0, 0) else None)
        if boxes:
            ax.bxp(boxes, positions=positions, widths=width * 0.8, showfliers=False, patch_artist=True,
                   boxprops={"facecolor": f"C{j}", "alpha": 0.6}, medianprops={"color": "black"})
        ax.plot([], [], color=f"C{j}", lw=6, alpha=0.6, label=_display(a))
    ax.set_xticks(x0, [str(t) for t in tests])
    ax.set_xlabel("test")
    default_label = "distance covered D (m), one run's mean" if dv == "distance" else str(dv)
    ax.set_ylabel(default_label if ylabel is None else ylabel)
    ax.grid(True, axis="y", lw=0.3, alpha=0.5)
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(arms) + 1, fontsize="small", frameon=False)
    return _save(fig, frames, stem)


def fitness_curves(curves: dict[str, np.ndarray], stem, ylabel="best distance (m)") -> list[Path]:
    """Both evolutions: best-so-far fitness vs generation (1-based), per arm.

    curves: arm -> array (n_runs, n_generations). Every run (seed) is drawn thin, the median over runs
    thick and the 25-75 % band shaded. Statistics are over the finite runs of each generation (NaN
    where none is).
    CSV columns: arm, generation, series (run | median | q25 | q75), run (index for series "run",
    empty otherwise), value.
    """
    cv = _check_curves(curves)
    fig = _figure((6.0, 4.0))
    ax = fig.add_subplot()
    frames = []
    for k, (arm, y) in enumerate(cv.items()):
        color = f"C{k}"
        gen = np.arange(1, y.shape[1] + 1)
        for r in range(y.shape[0]):
            ax.plot(gen, y[r], color=color, lw=0.6, alpha=0.35)
            frames.append(pd.DataFrame({"arm": arm, "generation": gen, "series": "run", "run": r, "value": y[r]}))
        with warnings.catch_warnings():  # all-NaN generations give NaN (a gap), which is intended
            warnings.simplefilter("ignore", RuntimeWarning)
            q25, med, q75 = np.nanpercentile(y, [25.0, 50.0, 75.0], axis=0)
        ok = np.isfinite(q25) & np.isfinite(q75)
        ax.fill_between(gen, q25, q75, where=ok, color=color, alpha=0.2, lw=0)
        ax.plot(gen, med, color=color, lw=2.0, label=f"{_display(arm)} (median of {y.shape[0]})")
        for name, v in (("median", med), ("q25", q25), ("q75", q75)):
            frames.append(pd.DataFrame({"arm": arm, "generation": gen, "series": name, "run": pd.NA, "value": v}))
    band = [Line2D([], [], color="0.5", lw=6, alpha=0.3, label="25–75 % of runs"),
            Line2D([], [], color="0.5", lw=0.6, alpha=0.6, label="single runs")]
    ax.legend(handles=ax.get_legend_handles_labels()[0] + band, loc="lower right", fontsize="small")
    ax.set_xlabel("generation")
    ax.set_ylabel(ylabel)
    return _save(fig, frames, stem)


def evolution_fitness(generation, best, mean, stem, title: str = "", ylabel: str = "distance (m)") -> list[Path]:
    """One evolution (`mjx-fable evolve`'s fitness.png): per generation, each run's best and mean score
    of its population, one colour per run (best solid, mean dashed).

    generation: (G,) the logged generation numbers (0-based); best, mean: (n_runs, G), NaN where unknown
    (drawn as gaps).
    CSV columns: run, generation, best, mean.
    """
    gen = np.asarray(generation, np.float64)
    cv = _check_curves({"best": best, "mean": mean})
    b, m = cv["best"], cv["mean"]
    if b.shape != m.shape or gen.shape != (b.shape[1],):
        raise ValueError(f"best {b.shape}, mean {m.shape} and generation {gen.shape}: expected (n_runs, G) twice and (G,)")
    fig = _figure((6.0, 4.0))
    ax = fig.add_subplot()
    frames = []
    for r in range(b.shape[0]):
        color = f"C{r % 10}"
        ax.plot(gen, b[r], color=color, lw=1.4, marker="." if len(gen) < 30 else None,
                label=f"run {r}" if b.shape[0] <= 10 else None)
        ax.plot(gen, m[r], color=color, lw=1.0, ls="--")
        frames.append(pd.DataFrame({"run": r, "generation": gen.astype(int), "best": b[r], "mean": m[r]}))
    style = [Line2D([], [], color="0.3", lw=1.4, label="best of the population"),
             Line2D([], [], color="0.3", lw=1.0, ls="--", label="mean of the population")]
    ax.legend(handles=ax.get_legend_handles_labels()[0] + style, loc="best", fontsize="small")
    ax.set_xlabel("generation")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, lw=0.3, alpha=0.5)
    return _save(fig, frames, stem)


def stars(p: float | None) -> str:
    """Significance label of a p-value: '***' p < 0.001, '**' p < 0.01, '*' p < 0.05, else 'n.s.'
    (a NaN or None p, e.g. from a degenerate test — study/stats.py writes NaN as None — is 'n.s.')."""
    p = math.nan if p is None else float(p)
    if not (math.isnan(p) or 0.0 <= p <= 1.0):
        raise ValueError(f"p-value must lie in [0, 1], got {p}")
    for level, label in STAR_LEVELS:
        if p < level:
            return label
    return "n.s."


# ---------------------------------------------------------------------------------------------- checks


def _check_traces(traces: Any, keys: Sequence[str], what: str = "traces") -> dict[str, dict[str, np.ndarray]]:
    """Validate controller -> trace and return float64 copies of the fields in `keys`."""
    if not isinstance(traces, Mapping):
        raise ValueError(f"{what}: expected a dict of controller label -> trace, got {type(traces).__name__}")
    if not traces:
        raise ValueError(f"{what}: empty dict, need at least one controller's trace")
    out = {}
    for label, trace in traces.items():
        if hasattr(trace, "_asdict"):  # a rollout.Trace
            trace = trace._asdict()
        if not isinstance(trace, Mapping):
            raise ValueError(f"{what}[{label!r}]: expected a dict of arrays, got {type(trace).__name__}")
        missing = [k for k in keys if k not in trace]
        if missing:
            raise ValueError(f"{what}[{label!r}]: missing key(s) {missing} (this figure needs {list(keys)})")
        fields = {}
        for k in keys:
            try:
                fields[k] = np.array(trace[k], dtype=float)
            except (TypeError, ValueError) as e:
                raise ValueError(f"{what}[{label!r}][{k!r}]: not numeric ({e})") from None
        n = fields["t"].shape[0] if fields["t"].ndim == 1 else None
        if n is None:
            raise ValueError(f"{what}[{label!r}]['t']: shape {fields['t'].shape}, expected (N,) "
                             "(index a batched trace to one rollout first)")
        if n == 0:
            raise ValueError(f"{what}[{label!r}]: no records (t is empty)")
        for k in keys:
            want = (n,) + TRACE_FIELDS[k]
            if fields[k].shape != want:
                expected = "(N" + "".join(f", {s}" for s in TRACE_FIELDS[k]) + ")"
                raise ValueError(f"{what}[{label!r}][{k!r}]: shape {fields[k].shape}, expected {expected} "
                                 f"with N = {n} from 't'")
        out[str(label)] = fields
    return out


def _check_reference(reference, traces: dict, keys: Sequence[str]) -> dict | None:
    if reference is None:
        return None
    ref = _check_traces(reference, keys, what="reference")
    missing = [k for k in traces if k not in ref]
    extra = [k for k in ref if k not in traces]
    if missing or extra:
        raise ValueError(f"reference: must have the same keys as traces; missing {missing}, extra {extra}")
    return ref


def _check_legs(legs) -> tuple[int, int]:
    try:
        a, b = legs
    except (TypeError, ValueError):
        raise ValueError(f"legs: expected two leg indices, got {legs!r}") from None
    for v in (a, b):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 0 <= v < N_LEGS:
            raise ValueError(f"legs: indices must be ints in [0, {N_LEGS}), got {legs!r}")
    if a == b:
        raise ValueError(f"legs: need two different legs, got {legs!r}")
    return int(a), int(b)


def _check_table(table, columns: Sequence[str], dv: str) -> pd.DataFrame:
    if isinstance(table, pd.DataFrame):
        df = table
    elif isinstance(table, Mapping):
        lengths = {}
        for k, v in table.items():
            arr = np.asarray(v)
            if arr.ndim != 1:
                raise ValueError(f"table[{k!r}]: expected a 1-D column, got shape {arr.shape}")
            lengths[k] = arr.shape[0]
        if len(set(lengths.values())) > 1:
            raise ValueError(f"table: columns of unequal length {lengths}")
        df = pd.DataFrame({k: np.asarray(v) for k, v in table.items()})
    else:
        raise ValueError(f"table: expected a DataFrame or a dict of arrays, got {type(table).__name__}")
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"table: missing column(s) {missing} (has {list(df.columns)})")
    if len(df) == 0:
        raise ValueError("table: no rows")
    if not pd.api.types.is_numeric_dtype(df[dv]) or pd.api.types.is_bool_dtype(df[dv]):
        raise ValueError(f"table[{dv!r}]: not numeric (dtype {df[dv].dtype})")
    for c in columns:
        if c != dv and df[c].isna().any():
            raise ValueError(f"table[{c!r}]: has missing values")
    return df


def _check_effects(simple_effects, grounds: list) -> dict:
    """simple_effects -> {ground key: p}, every ground one of the table's."""
    if simple_effects is None:
        return {}
    known = {_key(g): g for g in grounds}
    out = {}
    for i, e in enumerate(simple_effects):
        if not isinstance(e, Mapping) or "ground" not in e or "p" not in e:
            raise ValueError(f"simple_effects[{i}]: expected a dict with keys 'ground' and 'p', got {e!r}")
        k = _key(e["ground"])
        if k not in known:
            raise ValueError(f"simple_effects[{i}]: ground {e['ground']!r} is not in the table's grounds {grounds}")
        if k in out:
            raise ValueError(f"simple_effects[{i}]: ground {e['ground']!r} given twice")
        stars(e["p"])  # validates the range
        out[k] = math.nan if e["p"] is None else float(e["p"])
    return out


def _check_curves(curves) -> dict[str, np.ndarray]:
    if not isinstance(curves, Mapping):
        raise ValueError(f"curves: expected a dict of arm -> array (n_runs, n_generations), got {type(curves).__name__}")
    if not curves:
        raise ValueError("curves: empty dict, need at least one arm")
    out = {}
    for arm, y in curves.items():
        try:
            y = np.array(y, dtype=float)
        except (TypeError, ValueError) as e:
            raise ValueError(f"curves[{arm!r}]: not numeric ({e})") from None
        if y.ndim != 2:
            raise ValueError(f"curves[{arm!r}]: shape {y.shape}, expected (n_runs, n_generations) "
                             "(one run: y[None])")
        if 0 in y.shape:
            raise ValueError(f"curves[{arm!r}]: shape {y.shape} has no runs or no generations")
        out[str(arm)] = y
    return out


def _key(g):
    """Comparable key for a ground value: numbers by float value (0.3 == np.float32(0.3) as float64)."""
    if isinstance(g, (bool, np.bool_)):
        return ("b", bool(g))
    if isinstance(g, (int, float, np.integer, np.floating)):
        return ("n", float(g))
    return ("s", str(g))


def _plain(v):
    """A numpy scalar as the Python one (for messages: 0, not np.int64(0))."""
    return v.item() if isinstance(v, np.generic) else v


def _ordered(col: pd.Series) -> list:
    if pd.api.types.is_numeric_dtype(col) and not pd.api.types.is_bool_dtype(col):
        return sorted(pd.unique(col))
    return list(pd.unique(col))


# ---------------------------------------------------------------------------------------------- drawing


def _figure(size: tuple[float, float]) -> Figure:
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)  # Agg for this figure only: no global backend switch
    return fig


def _panels(n: int, sharex: bool = False, sharey: bool = False, colorbar: bool = False):
    w, h = PANEL_SIZE
    fig = _figure((w * n + (0.8 if colorbar else 0.0), h))
    axes = fig.subplots(1, n, sharex=sharex, sharey=sharey, squeeze=False)[0]
    return fig, list(axes)


def _display(label) -> str:
    return str(label).replace("_", "-")


def _titled(ax, label: str, xlabel: str, ylabel: str) -> None:
    ax.set_title(_display(label))
    ax.set_xlabel(xlabel)
    if ax.get_subplotspec().is_first_col():
        ax.set_ylabel(ylabel)
    ax.grid(True, lw=0.3, alpha=0.5)


def _time_norm(traces: dict) -> Normalize:
    t = np.concatenate([d["t"] for d in traces.values()])
    t = t[np.isfinite(t)]
    if t.size == 0 or t.min() == t.max():
        lo = float(t[0]) if t.size else 0.0
        return Normalize(lo, lo + 1.0)
    return Normalize(float(t.min()), float(t.max()))


def _time_line(ax, x: np.ndarray, y: np.ndarray, t: np.ndarray, norm: Normalize) -> LineCollection:
    """Path (x, y) coloured by time; a segment touching a non-finite point is left out (a gap)."""
    pts = np.stack([x, y], axis=-1)
    seg = np.stack([pts[:-1], pts[1:]], axis=1)  # (N-1, 2, 2)
    ok = np.all(np.isfinite(seg), axis=(1, 2)) & np.isfinite(t[:-1])
    lc = LineCollection(seg[ok], cmap=TIME_CMAP, norm=norm, lw=1.0, zorder=3)
    lc.set_array(t[:-1][ok])
    ax.add_collection(lc)
    fin = np.isfinite(x) & np.isfinite(y)
    if fin.any():  # the collection alone does not always extend the data limits
        ax.update_datalim(pts[fin])
    ax.autoscale_view()
    return lc


def _p_text(p: float) -> str:
    if math.isnan(p):
        return "p = n/a"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def _save(fig: Figure, frames: list[pd.DataFrame], stem) -> list[Path]:
    png = Path(f"{os.fspath(stem)}.png")
    csv = Path(f"{os.fspath(stem)}.csv")
    buf = io.BytesIO()  # rendered in memory, then written all or nothing (a full disk keeps the old figure)
    fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    files.atomic_write(png, buf.getvalue())
    files.atomic_write(csv, pd.concat(frames, ignore_index=True).to_csv(index=False))
    return [png, csv]
