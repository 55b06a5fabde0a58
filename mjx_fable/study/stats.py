"""Statistics of the robustness test (paper §3, Figure 6): two-way repeated-measures ANOVA.

The paper evaluates 15 perturbed robots x 3 ground frictions x 10 repetitions with each of the two
controllers and analyses the distance D with a two-way repeated-measures ANOVA, controller x ground,
the robots as subjects. A robot's value in a cell is the mean of its 10 repetitions (`cell_means`), so
the ANOVA sees one number per robot and cell, and repetitions only reduce the noise of that number.

What `rm_anova` reports, and how it is computed:

- ANOVA table: `pingouin.rm_anova` on the cell means (sums of squares of the univariate
  repeated-measures model; each effect is tested against its own effect x subject error term), with
  partial eta squared np2 = SS_effect / (SS_effect + SS_error). Paper: interaction
  F(1.412, 19.767) = 4.288, p = 0.04, eps = 0.706, np2 = 0.234.
- Greenhouse-Geisser: eps = tr(M)^2 / (d tr(M^2)), M the covariance matrix (over subjects) of the d
  orthonormal contrasts of the effect (for the interaction: the Kronecker product of the factors'
  contrasts), so 1/d <= eps <= 1; the corrected test keeps F and uses eps*ddof1, eps*ddof2. Fewer
  degrees of freedom widen the F distribution, so the corrected p is the larger one in the upper tail;
  for F below ~1.5 (p > ~0.2) it can come out slightly smaller.
  An effect with one degree of freedom is spherical by construction: no correction (None).
- Mauchly's test of sphericity for each effect with more than one degree of freedom:
  `pingouin.sphericity`, W = det(M) / (tr(M)/d)^d, chi2 = -(n - 1 - (2d^2 + d + 2) / (6d)) ln W with
  d(d+1)/2 - 1 degrees of freedom (Paper: interaction chi2(2) = 7.003, p = 0.03). For d >= 3 pingouin
  adds a second-order term to p with the number of conditions k in it: `sphericity` takes the effect's
  own cells (k = levels of b for the main effect of b), pingouin's ANOVA table all a*b cells (R's
  convention), so their p differ slightly; for d = 2 (3 grounds) both are the plain chi2(2) tail.
- Studentized residuals (normality and outliers, as in the paper): the cell means are fitted by OLS
  with the model dv ~ C(subject) + C(a) * C(b), i.e. a subject effect plus one mean per cell: the
  univariate model of the repeated-measures ANOVA, whose residuals (subject x cell interaction) are its
  error terms. Each residual e_i is divided by s_(i) sqrt(1 - h_ii), where h_ii is its leverage
  (1/n + 1/k - 1/(nk) in a balanced n-subject, k-cell design) and s_(i) the residual standard deviation
  of the fit without observation i (externally studentized residual,
  `statsmodels ... get_influence().resid_studentized_external`). Under normal errors each follows
  Student's t with (n - 1)(k - 1) - 1 degrees of freedom, so |r| > 3 has a known, small false-alarm rate.
  Shapiro-Wilk (`scipy.stats.shapiro`) is run on all n*k of them together; they are not independent
  (the raw residuals sum to zero over each subject and each cell), so its p is approximate. Note that
  SPSS, whose wording the paper follows, saves residuals of the multivariate model instead (each value
  minus its cell's mean over subjects, divided by that cell's standard deviation times sqrt(1 - 1/n)),
  which keep the between-subject differences that the within-subject tests remove.
- Simple main effects of the first factor (controller) at each level of the second (ground), on the
  cell means: with two controllers a paired t-test over subjects (`pingouin.ttest`), with more a
  one-way repeated-measures ANOVA (Greenhouse-Geisser corrected p); Holm's correction across grounds.

Factor levels are sorted (a categorical column keeps its category order); "first" and "second"
controller below refer to that order.

With S independent evolutions per arm (`evolve.n_runs`), the unit of replication of the paper's claim
("adapt-in-evo walks farther") is the run, not the robot: the ANOVA above is per run, and across runs

- `run_means` pairs the arms by run index: per run (and per ground, say), each arm's mean distance
  over that run's rollouts;
- `sign_test` counts the runs where the first arm's value is larger, smaller or equal, and tests the
  count against a fair coin: two-sided exact binomial test (`scipy.stats.binomtest`, p = 0.5) over the
  runs that differ. A tie counts as neither (the test's n is wins + losses). It assumes nothing about
  the distances' distribution; with S runs its smallest p is 2 / 2^S (0.25 at S = 3, 0.0020 at S = 10);
- `run_summary` describes one arm's values over the runs: median, quartiles (linear interpolation,
  numpy's default), min and max;
- `paired_effect` gives the size of the difference and the study's power: the mean over runs of the
  paired difference d_s = a_s - b_s with its 95 % confidence interval (Student's t with S - 1 degrees of
  freedom, `scipy.stats.t`), the standardised effect d_z = mean(d) / sd(d) (sample sd; Cohen's d for
  paired samples), the paired t-test's p (`scipy.stats.ttest_rel`), and the runs per arm a paired t-test
  needs for 80 % power at alpha = 0.05, two-sided, if the true effect were the observed d_z
  (`statsmodels.stats.power.TTestPower().solve_power`, the noncentral t). The observed effect of a
  small study is itself uncertain (and, where it is the significant one, inflated), so this number is
  a planning estimate, not a promise.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pingouin as pg
import scipy.stats
import statsmodels.api as sm
from statsmodels.stats.power import TTestPower

ALPHA = 0.05  # significance level of the "spherical" and "normal" flags, and of the power analysis
POWER = 0.80  # the power `paired_effect` plans for
MAX_PLANNED_RUNS = 100_000  # `paired_effect` reports a need beyond this as None (an effect near zero)
OUTLIER_LIMIT = 3.0  # |studentized residual| above this is an outlier (paper: "greater than ±3")


def _py(x):
    """A JSON-able scalar: numpy scalars to Python, NaN/inf to None."""
    if x is None:
        return None
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _frame(table, columns: list[str]) -> pd.DataFrame:
    """The needed columns of a DataFrame or of a dict of equal-length 1-D arrays."""
    if len(set(columns)) != len(columns):
        raise ValueError(f"subject, within and dv must be distinct columns, got {columns}")
    have = list(table.columns) if isinstance(table, pd.DataFrame) else list(table)
    for c in columns:
        if c not in have:
            raise ValueError(f"table has no column {c!r} (columns: {have})")
    if isinstance(table, pd.DataFrame):
        return table[columns].reset_index(drop=True)
    arrays = {c: np.asarray(table[c]) for c in columns}
    for c, a in arrays.items():
        if a.ndim != 1:
            raise ValueError(f"column {c!r}: must be 1-D, got shape {a.shape}")
    lengths = {c: a.shape[0] for c, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"columns differ in length: {lengths}")
    return pd.DataFrame(arrays)


def _where(row: pd.Series, names: list[str]) -> str:
    return ", ".join(f"{n}={_py(row[n])!r}" for n in names)


def cell_means(table, dv="distance", subject="robot", within=("controller", "ground")) -> pd.DataFrame:
    """Mean of dv over the repetitions of each subject x within cell.

    table: long format, one row per rollout: a DataFrame or a dict of equal-length 1-D arrays with at
      least the columns subject, *within and dv (others, e.g. "repeat", are ignored).
    Returns a DataFrame with columns [subject, *within, dv], one row per subject and cell, sorted by
    subject then by the within levels. Cells may hold different numbers of repetitions.
    Raises ValueError naming the column for a missing column, a missing label or a non-finite (or
    non-numeric) dv, and naming the subject and cell when a subject lacks a cell.
    """
    within = list(within)
    keys = [subject, *within]
    df = _frame(table, [*keys, dv])
    for c in keys:
        n_missing = int(df[c].isna().sum())
        if n_missing:
            raise ValueError(f"column {c!r}: {n_missing} missing value(s)")
    if not pd.api.types.is_numeric_dtype(df[dv]) or pd.api.types.is_bool_dtype(df[dv]):
        raise ValueError(f"column {dv!r}: must be numeric, got dtype {df[dv].dtype}")
    bad = ~np.isfinite(df[dv].to_numpy(dtype=float))
    if bad.any():
        first = df[bad].iloc[0]
        raise ValueError(
            f"column {dv!r}: {int(bad.sum())} non-finite value(s), the first at {_where(first, keys)}"
        )
    means = df.groupby(keys, sort=True, observed=True)[dv].mean()
    full = pd.MultiIndex.from_product([means.index.unique(level=k) for k in keys], names=keys)
    missing = full.difference(means.index)
    if len(missing):
        first = pd.Series(dict(zip(keys, missing[0])))
        raise ValueError(
            f"unbalanced design: {subject} {_py(first[subject])!r} has no rows for "
            f"{_where(first, within)} ({len(missing)} missing subject x cell combination(s)); "
            f"every {subject} needs every cell"
        )
    return means.reset_index()


def _levels(cells: pd.DataFrame, name: str) -> list:
    return [_py(v) for v in cells.groupby(name, sort=True, observed=True).size().index]


def _studentized_residuals(cells: pd.DataFrame, dv: str, subject: str, within: list[str]) -> np.ndarray:
    """Externally studentized residuals of OLS dv ~ C(subject) + C(a) * C(b) (see module docstring)."""
    cell = cells.groupby(within, sort=True, observed=True).ngroup()
    x = pd.concat(
        [
            pd.get_dummies(cells[subject].astype("category"), prefix="s", drop_first=True, dtype=float),
            pd.get_dummies(cell.astype("category"), prefix="c", drop_first=True, dtype=float),
        ],
        axis=1,
    )
    fit = sm.OLS(cells[dv].to_numpy(dtype=float), sm.add_constant(x.to_numpy(), has_constant="add")).fit()
    return np.asarray(fit.get_influence().resid_studentized_external)


def _simple_effects(cells: pd.DataFrame, dv: str, subject: str, a: str, b: str, levels: dict) -> list[dict]:
    """Effect of a at each level of b, on the cell means, with Holm's correction across levels of b."""
    rows = []
    for g in levels[b]:
        sub = cells[cells[b] == g]
        wide = sub.pivot(index=subject, columns=a, values=dv)[levels[a]]
        row = {b: g}
        for la in levels[a]:
            row[f"mean_{la}"] = _py(float(wide[la].mean()))
            row[f"sd_{la}"] = _py(float(wide[la].std(ddof=1)))
        if len(levels[a]) == 2:
            x, y = (wide[la].to_numpy() for la in levels[a])
            t = pg.ttest(x, y, paired=True).iloc[0]
            row.update(
                test="paired t",
                T=_py(float(t["T"])),
                dof=_py(float(t["dof"])),
                p=_py(float(t["p_val"])),
                mean_diff=_py(float(np.mean(x - y))),
                # d_av = mean(x - y) / ((sd(x) + sd(y)) / 2) (Lakens 2013), signed: first minus second
                cohen_d=_py(float(pg.compute_effsize(x, y, paired=True, eftype="cohen"))),
                # d_z = mean(x - y) / sd(x - y) = T / sqrt(n)
                cohen_dz=_py(float(pg.compute_effsize(x, y, paired=True, eftype="cohen_dz"))),
            )
        else:
            aov = pg.rm_anova(data=sub, dv=dv, within=a, subject=subject, correction=True, effsize="np2").iloc[0]
            row.update(
                test="rm anova",
                F=_py(float(aov["F"])),
                ddof1=int(aov["ddof1"]),
                ddof2=int(aov["ddof2"]),
                eps=_py(float(aov["eps"])),
                p_unc=_py(float(aov["p_unc"])),
                p=_py(float(aov["p_GG_corr"])),  # GG-corrected
                np2=_py(float(aov["np2"])),
            )
        rows.append(row)
    p_holm = pg.multicomp([r["p"] for r in rows], method="holm")[1]
    for r, ph in zip(rows, p_holm):
        r["p_holm"] = _py(float(ph))
    return rows


def rm_anova(table, dv="distance", subject="robot", within=("controller", "ground")) -> dict:
    """Two-way repeated-measures ANOVA of dv, within = (a, b), on the cell means of `table`.

    table: as for `cell_means` (raw rollouts or cell means: the result is the same).
    Returns a JSON-able dict (plain Python numbers, NaN -> None):
      "dv", "subject": the column names; "n_subjects"; "levels": {factor: [levels in order]};
      "anova": one row per effect (a, b, "a * b"): "source", "ddof1", "ddof2", "F", "p_unc", "eps",
        "ddof1_gg", "ddof2_gg", "p_gg" (Greenhouse-Geisser; None for one-degree-of-freedom effects),
        "np2" (partial eta squared);
      "sphericity": {effect: {"W", "chi2", "dof", "p", "spherical" (p > ALPHA)}} for each effect with
        more than one degree of freedom (Mauchly);
      "normality": {"W", "p", "normal" (p > ALPHA)}: Shapiro-Wilk on the studentized residuals;
      "outliers": [{subject, a, b, "residual"}] with |studentized residual| > OUTLIER_LIMIT;
      "simple_effects": one row per level of b: {b: level, "test", "mean_<a level>", "sd_<a level>"
        (over subjects' cell means), "p", "p_holm" (Holm across levels of b), and for two levels of a
        "T", "dof", "mean_diff", "cohen_d", "cohen_dz" (first level minus second), for more "F",
        "ddof1", "ddof2", "eps", "p_unc", "np2" ("p" is then GG-corrected)}.
    See the module docstring for how each is computed. Raises ValueError for bad input (see
    `cell_means`), for other than two within factors, a factor with one level or fewer than 3 subjects.
    """
    within = list(within)
    if len(within) != 2:
        raise ValueError(f"within: need exactly two factors, got {within}")
    a, b = within
    cells = cell_means(table, dv=dv, subject=subject, within=within)
    levels = {w: _levels(cells, w) for w in within}
    for w, lv in levels.items():
        if len(lv) < 2:
            raise ValueError(f"within factor {w!r}: needs at least 2 levels, got {lv}")
    n = int(cells[subject].nunique())
    if n < 3:
        raise ValueError(f"column {subject!r}: needs at least 3 subjects, got {n}")

    aov = pg.rm_anova(data=cells, dv=dv, within=within, subject=subject, effsize="np2")
    anova = []
    sphericity = {}
    for _, r in aov.iterrows():
        ddof1, ddof2 = int(r["ddof1"]), int(r["ddof2"])
        row = {"source": r["Source"], "ddof1": ddof1, "ddof2": ddof2, "F": _py(float(r["F"])),
               "p_unc": _py(float(r["p_unc"])), "eps": None, "ddof1_gg": None, "ddof2_gg": None,
               "p_gg": None, "np2": _py(float(r["np2"]))}
        if ddof1 > 1:
            eps = float(r["eps"])
            row.update(eps=_py(eps), ddof1_gg=_py(eps * ddof1), ddof2_gg=_py(eps * ddof2),
                       p_gg=_py(float(r["p_GG_corr"])))
            factors = [a, b] if r["Source"] == f"{a} * {b}" else [r["Source"]]
            s = pg.sphericity(cells, dv=dv, within=factors, subject=subject)
            sphericity[r["Source"]] = {"W": _py(float(s.W)), "chi2": _py(float(s.chi2)), "dof": int(s.dof),
                                       "p": _py(float(s.pval)), "spherical": bool(s.pval > ALPHA)}
        anova.append(row)

    resid = _studentized_residuals(cells, dv, subject, within)
    if np.all(np.isfinite(resid)):
        sw = scipy.stats.shapiro(resid)
        normality = {"W": _py(float(sw.statistic)), "p": _py(float(sw.pvalue)), "normal": bool(sw.pvalue > ALPHA)}
    else:  # a perfectly additive table: residuals 0 / 0
        normality = {"W": None, "p": None, "normal": None}
    outliers = [
        {subject: _py(cells[subject].iloc[i]), a: _py(cells[a].iloc[i]), b: _py(cells[b].iloc[i]),
         "residual": float(resid[i])}
        for i in np.flatnonzero(np.abs(resid) > OUTLIER_LIMIT)
    ]
    return {
        "dv": dv,
        "subject": subject,
        "n_subjects": n,
        "levels": levels,
        "anova": anova,
        "sphericity": sphericity,
        "normality": normality,
        "outliers": outliers,
        "simple_effects": _simple_effects(cells, dv, subject, a, b, levels),
    }


def _f(x, fmt: str = ".3f") -> str:
    return "–" if x is None else format(x, fmt)


def _p(p) -> str:
    if p is None:
        return "–"
    return f"{p:.1e}" if p < 1e-4 else f"{p:.4f}"


def format_anova(result: dict) -> str:
    """A markdown block of `rm_anova`'s result: ANOVA table, Mauchly, normality, outliers, simple effects."""
    a, b = result["levels"]
    subject = result["subject"]
    lines = [
        f"**Two-way repeated-measures ANOVA** of {result['dv']}: {a} × {b}, "
        f"{result['n_subjects']} {subject}s as subjects (cell = mean over repetitions)",
        "",
        "| effect | df | F | p | ε (GG) | df (GG) | p (GG) | partial η² |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in result["anova"]:
        df_gg = "–" if r["eps"] is None else f"{r['ddof1_gg']:.3f}, {r['ddof2_gg']:.3f}"
        lines.append(
            f"| {r['source']} | {r['ddof1']}, {r['ddof2']} | {_f(r['F'])} | {_p(r['p_unc'])} | "
            f"{_f(r['eps'])} | {df_gg} | {_p(r['p_gg'])} | {_f(r['np2'])} |"
        )
    lines.append("")
    spher = [
        f"{k}: W = {_f(s['W'])}, χ²({s['dof']}) = {_f(s['chi2'])}, p = {_p(s['p'])}"
        f" ({'met' if s['spherical'] else 'violated'})"
        for k, s in result["sphericity"].items()
    ]
    lines.append("Mauchly's test of sphericity: " + ("; ".join(spher) if spher else "no effect with > 1 df") + ".")
    nm = result["normality"]
    verdict = "–" if nm["normal"] is None else ("normal" if nm["normal"] else "not normal")
    lines.append(f"Shapiro–Wilk on the studentized residuals: W = {_f(nm['W'])}, p = {_p(nm['p'])} ({verdict}).")
    out = [f"{o[subject]!r} / {o[a]!r} / {o[b]!r}: {o['residual']:.2f}" for o in result["outliers"]]
    lines.append(f"Outliers (|studentized residual| > {OUTLIER_LIMIT:g}): " + ("; ".join(out) if out else "none") + ".")
    lines.append("")
    se = result["simple_effects"]
    la = result["levels"][a]
    means = " | ".join(f"{x} mean ± sd" for x in la)
    lines.append(f"Simple main effects of {a} per {b} ({se[0]['test']}, Holm across {b}s):")
    lines.append("")
    if se[0]["test"] == "paired t":
        lines += [f"| {b} | {means} | T | df | p | p (Holm) | Cohen d_av |", "|---" * (len(la) + 6) + "|"]
        for r in se:
            ms = " | ".join(f"{r[f'mean_{x}']:.3f} ± {r[f'sd_{x}']:.3f}" for x in la)
            lines.append(f"| {r[b]} | {ms} | {_f(r['T'])} | {_f(r['dof'], 'g')} | {_p(r['p'])} | "
                         f"{_p(r['p_holm'])} | {_f(r['cohen_d'])} |")
    else:
        lines += [f"| {b} | {means} | F | df | ε (GG) | p (GG) | p (Holm) |", "|---" * (len(la) + 6) + "|"]
        for r in se:
            ms = " | ".join(f"{r[f'mean_{x}']:.3f} ± {r[f'sd_{x}']:.3f}" for x in la)
            lines.append(f"| {r[b]} | {ms} | {_f(r['F'])} | {r['ddof1']}, {r['ddof2']} | {_f(r['eps'])} | "
                         f"{_p(r['p'])} | {_p(r['p_holm'])} |")
    return "\n".join(lines) + "\n"


def interaction(result: dict) -> dict | None:
    """The interaction row ("a * b") of `rm_anova`'s "anova" table, or None where it has none."""
    return next((r for r in result["anova"] if "*" in str(r["source"])), None)


def effect_p(row: dict) -> float | None:
    """An ANOVA row's p: Greenhouse-Geisser corrected where it has a correction, else uncorrected."""
    return row["p_unc"] if row.get("p_gg") is None else row["p_gg"]


def _finite_1d(name: str, values) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be numeric, got {values!r}") from None
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"{name}: need a non-empty 1-D sequence (one value per run), got shape {v.shape}")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise ValueError(f"{name}: {bad.size} non-finite value(s), the first at run {int(bad[0])}")
    return v


def sign_test(a, b) -> dict:
    """Two-sided sign test of paired values a[s] vs b[s], one pair per run s (see the module docstring).

    a, b: 1-D, equal length S >= 1, finite.
    Returns a JSON-able dict: "n" (S), "wins" (runs with a > b), "losses" (a < b), "ties" (a == b,
    counted as neither), "p": the two-sided exact binomial p of wins out of wins + losses at 1/2, None
    when every run ties. E.g. 3 wins of 3: p = 2 / 2^3 = 0.25; 3 wins, 1 tie: also 0.25.
    Raises ValueError naming the argument for an empty, non-1-D, non-numeric or non-finite input, and
    for unequal lengths.
    """
    a, b = _finite_1d("a", a), _finite_1d("b", b)
    if a.shape != b.shape:
        raise ValueError(f"a and b: need one value per run in each, got {a.size} and {b.size}")
    wins, losses = int(np.sum(a > b)), int(np.sum(a < b))
    p = None if wins + losses == 0 else float(scipy.stats.binomtest(wins, wins + losses, 0.5).pvalue)
    return {"n": int(a.size), "wins": wins, "losses": losses, "ties": int(a.size) - wins - losses, "p": p}


def run_summary(values) -> dict:
    """One arm's values over the runs: {"n", "median", "q25", "q75", "min", "max"} (plain floats).

    Quartiles by linear interpolation between order statistics (numpy's default; [1, 2, 3, 4]: q25 =
    1.75, median 2.5, q75 = 3.25). Raises ValueError for an empty, non-1-D or non-finite input.
    """
    v = _finite_1d("values", values)
    q25, med, q75 = np.percentile(v, [25.0, 50.0, 75.0])
    return {"n": int(v.size), "median": float(med), "q25": float(q25), "q75": float(q75),
            "min": float(np.min(v)), "max": float(np.max(v))}


def run_means(table, dv="distance", run="run", arm="arm", by=()) -> pd.DataFrame:
    """Each arm's mean dv per run (and per level of `by`): the arms paired by run index.

    table: long format, one row per rollout (a DataFrame or a dict of equal-length 1-D arrays) with
      the columns run, arm, *by and dv. In a balanced test (every robot and ground with the same
      repetitions, as the study's) the mean over a run's rollouts is also the mean of its robots' means.
    Returns a DataFrame indexed by [*by, run] (sorted), one column per arm level (sorted), no missing cell.
    Raises ValueError naming the column for a missing column, label or a non-finite dv, and naming the
    run and arm when a run lacks an arm (the winners are then not paired).
    """
    by = list(by)
    keys = [*by, run]
    df = _frame(table, [*keys, arm, dv])
    for c in (*keys, arm):
        if df[c].isna().any():
            raise ValueError(f"column {c!r}: {int(df[c].isna().sum())} missing value(s)")
    if not pd.api.types.is_numeric_dtype(df[dv]) or pd.api.types.is_bool_dtype(df[dv]):
        raise ValueError(f"column {dv!r}: must be numeric, got dtype {df[dv].dtype}")
    bad = ~np.isfinite(df[dv].to_numpy(dtype=float))
    if bad.any():
        raise ValueError(f"column {dv!r}: {int(bad.sum())} non-finite value(s), the first at "
                         f"{_where(df[bad].iloc[0], [*keys, arm])}")
    wide = df.groupby([*keys, arm], sort=True, observed=True)[dv].mean().unstack(arm)
    if wide.isna().any().any():
        where = wide.isna().stack()
        first = where[where].index[0]
        raise ValueError(f"unpaired runs: {dict(zip([*keys, arm], map(_py, first)))} has no rows "
                         f"({int(where.sum())} missing run x arm cell(s)); every {run} needs every {arm}")
    wide.columns = [_py(c) for c in wide.columns]
    return wide


def paired_effect(a, b, confidence: float = 0.95, power: float = POWER, alpha: float = ALPHA) -> dict:
    """The paired difference a[s] - b[s] over the runs s and the runs a study needs to detect it (module
    docstring). a, b: 1-D, equal length S >= 1, finite.

    Returns a JSON-able dict: "n" (S), "mean" (mean difference), "ci" ([low, high] at `confidence`;
    None for S < 2), "sd" (sample sd of the differences; None for S < 2), "dz" (mean / sd; None where sd
    is 0 or S < 2), "p" (paired t-test; None where it is undefined) and "runs_for_power" (the smallest
    integer number of runs per arm whose two-sided paired t-test at `alpha` has at least `power` at the
    observed dz; None where dz is None or 0, or where more than MAX_PLANNED_RUNS would be needed).
    E.g. differences [1, 2, 3]: mean 2, sd 1, dz 2, ci 2 ± t(0.975, 2) / sqrt(3) = [-0.484, 4.484].
    Raises ValueError as sign_test does.
    """
    a, b = _finite_1d("a", a), _finite_1d("b", b)
    if a.shape != b.shape:
        raise ValueError(f"a and b: need one value per run in each, got {a.size} and {b.size}")
    d = a - b
    n = int(d.size)
    out = {"n": n, "mean": float(np.mean(d)), "ci": None, "sd": None, "dz": None, "p": None, "runs_for_power": None,
           "confidence": confidence, "power": power, "alpha": alpha}
    if n < 2:
        return out
    sd = float(np.std(d, ddof=1))
    out["sd"] = sd
    half = float(scipy.stats.t.ppf(0.5 + confidence / 2.0, n - 1)) * sd / math.sqrt(n)
    out["ci"] = [out["mean"] - half, out["mean"] + half]
    if sd == 0.0:
        return out
    out["dz"] = out["mean"] / sd
    out["p"] = float(scipy.stats.ttest_rel(a, b).pvalue)
    if out["dz"] != 0.0:
        out["runs_for_power"] = runs_for_power(out["dz"], power, alpha)
    return out


def holm(pvalues) -> list[float | None]:
    """Holm's step-down adjustment of a family of p-values (`pingouin.multicomp`, as the simple effects
    use); a None (an undefined test) stays None and is not counted in the family."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    out: list[float | None] = [None] * len(pvalues)
    if idx:
        adjusted = pg.multicomp([pvalues[i] for i in idx], method="holm")[1]
        for i, a in zip(idx, adjusted):
            out[i] = float(a)
    return out


def runs_for_power(dz: float, power: float = POWER, alpha: float = ALPHA) -> int | None:
    """The smallest whole number of runs (pairs) at which a two-sided paired t-test at `alpha` reaches
    `power` for a true standardised effect dz (statsmodels' TTestPower, rounded up; at least 2), or None
    beyond MAX_PLANNED_RUNS."""
    analysis = TTestPower()
    if analysis.power(effect_size=abs(dz), nobs=MAX_PLANNED_RUNS, alpha=alpha, alternative="two-sided") < power:
        return None
    n = analysis.solve_power(effect_size=abs(dz), nobs=None, alpha=alpha, power=power, alternative="two-sided")
    n = max(2, int(math.ceil(float(np.asarray(n).reshape(-1)[0]) - 1e-9)))
    # solve_power's root is approximate; step to the exact smallest integer with the power.
    while n > 2 and analysis.power(effect_size=abs(dz), nobs=n - 1, alpha=alpha, alternative="two-sided") >= power:
        n -= 1
    while analysis.power(effect_size=abs(dz), nobs=n, alpha=alpha, alternative="two-sided") < power:
        n += 1
    return n


# ------------------------------------------------------------------------ across studies (compare)


def mann_whitney_p(a, b) -> float | None:
    """The two-sided Mann-Whitney U p of two groups of run means (`scipy.stats.mannwhitneyu`, exact for
    small samples without ties), or None when both hold one run (no test)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.size + b.size <= 2:
        return None
    return float(scipy.stats.mannwhitneyu(a, b, alternative="two-sided").pvalue)


def wilcoxon_side(d, alpha: float = ALPHA) -> str:
    """Which side a paired Wilcoxon signed-rank test over the differences `d` (A - B, matched cells)
    favours at `alpha`: "a" or "b" (by the median difference's sign), or "neither" (p >= alpha; all-zero
    differences are p = 1)."""
    d = np.asarray(d, np.float64)
    p = 1.0 if np.all(d == 0) else float(scipy.stats.wilcoxon(d).pvalue)
    return "neither" if p >= alpha else ("a" if np.median(d) > 0 else "b")
