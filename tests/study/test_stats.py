"""Statistics of the robustness test: the two-way repeated-measures ANOVA finds a built-in interaction and
its simple effects, keeps its false-positive rate on null data, agrees with pingouin's documented example
and with statsmodels' AnovaRM, its Greenhouse-Geisser correction, Mauchly test and studentized residuals
equal independent computations, and bad tables fail with a message naming the column or subject."""

import json
import math

import numpy as np
import pandas as pd
import pingouin as pg
import pytest
import scipy.stats
from statsmodels.stats.anova import AnovaRM

from mjx_fable.study import stats

CONTROLLERS = ("adapt-after-evo", "adapt-in-evo")
GROUNDS = (0.3, 0.5, 0.95)
# Tolerance for two implementations of the same closed-form F statistics in float64: they differ
# only by summation order.
F_TOL = 1e-8
# Fewer degrees of freedom widen the F distribution: the Greenhouse-Geisser p is the larger one in the
# upper tail, but for F below ~1.54 (p > ~0.2; scanned over ddof1 <= 10, 3 to 1000 subjects, all eps)
# it can be the smaller one, so p_gg >= p_unc is asserted only above this F.
GG_SAME_P_BELOW_F = 2.0


def make_table(seed, effect=None, n_robots=15, repeats=10, controllers=CONTROLLERS, cell_sd=None):
    """Long table robots x controllers x grounds x repeats of distance = 1 + robot + robot-cell + effect + noise.

    robot ~ N(0, 0.3) per robot, robot-cell ~ N(0, 0.1) (or N(0, cell_sd[cell]) ) per robot and cell,
    noise ~ N(0, 0.3) per rollout; effect: {(controller, ground): added mean distance}.
    """
    rng = np.random.default_rng(seed)
    effect = effect or {}
    r, c, g, k = np.meshgrid(np.arange(n_robots), np.arange(len(controllers)), np.arange(len(GROUNDS)),
                             np.arange(repeats), indexing="ij")
    r, c, g, k = r.ravel(), c.ravel(), g.ravel(), k.ravel()
    sd = np.full((len(controllers), len(GROUNDS)), 0.1) if cell_sd is None else np.asarray(cell_sd)
    robot = rng.normal(0.0, 0.3, n_robots)
    robot_cell = rng.normal(0.0, 1.0, (n_robots, len(controllers), len(GROUNDS))) * sd
    mean = np.array([[effect.get((ci, gi), 0.0) for gi in GROUNDS] for ci in controllers])
    distance = 1.0 + robot[r] + robot_cell[r, c, g] + mean[c, g] + rng.normal(0.0, 0.3, r.size)
    return {"robot": r, "controller": np.asarray(controllers)[c], "ground": np.asarray(GROUNDS)[g],
            "repeat": k, "distance": distance}


def row(result, source):
    (r,) = [r for r in result["anova"] if r["source"] == source]
    return r


def orthonormal_contrasts(k):
    """(k, k-1) orthonormal columns orthogonal to the constant: the QR basis of the centring matrix."""
    return np.linalg.qr(np.eye(k) - 1.0 / k)[0][:, : k - 1]


def test_built_in_interaction_and_its_simple_effects():
    # adapt-in-evo walks 0.9 m further on low friction, 0.4 m on high, the same on medium (paper-like).
    table = make_table(1, {("adapt-in-evo", 0.3): 0.9, ("adapt-in-evo", 0.95): 0.4})
    res = stats.rm_anova(table)
    json.dumps(res, allow_nan=False)  # JSON-able, no NaN
    assert res["n_subjects"] == 15
    assert res["levels"] == {"controller": list(CONTROLLERS), "ground": list(GROUNDS)}
    assert [(r["source"], r["ddof1"], r["ddof2"]) for r in res["anova"]] == [
        ("controller", 1, 14), ("ground", 2, 28), ("controller * ground", 2, 28)]
    assert row(res, "controller * ground")["p_gg"] < 0.01
    by_ground = {s["ground"]: s for s in res["simple_effects"]}
    low, medium = by_ground[0.3], by_ground[0.5]
    assert low["test"] == "paired t" and low["dof"] == 14
    assert low["p_holm"] < 0.01 and low["mean_diff"] == pytest.approx(-0.9, abs=0.2)
    assert low["mean_adapt-in-evo"] - low["mean_adapt-after-evo"] == pytest.approx(-low["mean_diff"])
    # Null ground: the standard error of the mean paired difference is ~0.05 m, so 0.2 m is 4 SE.
    assert abs(medium["mean_diff"]) < 0.2 and medium["p"] > 0.05
    assert all(s["p_holm"] >= s["p"] for s in res["simple_effects"])
    # Raw rollouts and their cell means are the same analysis.
    assert stats.rm_anova(stats.cell_means(table)) == res


def test_null_data_keeps_the_false_positive_rate():
    # No effect at all: the interaction's p is uniform, so p < 0.05 in ~1 of 20 seeds; >= 4 of 20 has
    # probability 0.016, and fewer than 5 of 20 below 0.5 has 0.006. A wrong error term or df fails one.
    p = np.array([row(stats.rm_anova(make_table(seed)), "controller * ground")["p_gg"] for seed in range(20)])
    assert np.sum(p > 0.05) >= 17, p
    assert np.sum(p < 0.5) >= 5, p


def test_pingouin_documented_example_and_statsmodels_agree():
    # pingouin.sphericity's docstring (0.7.0), rm_anova2 dataset: interaction chi2 = 3.763, dof 2,
    # p = 0.152; Metric p = 0.878.
    data = pg.read_dataset("rm_anova2")
    res = stats.rm_anova(data, dv="Performance", subject="Subject", within=("Time", "Metric"))
    inter = res["sphericity"]["Time * Metric"]
    assert (round(inter["chi2"], 3), inter["dof"], round(inter["p"], 3)) == (3.763, 2, 0.152)
    assert round(res["sphericity"]["Metric"]["p"], 3) == 0.878
    assert set(res["sphericity"]) == {"Metric", "Time * Metric"}  # Time has 2 levels: nothing to test
    # F and uncorrected p against statsmodels' AnovaRM (an independent implementation), on the
    # documented data and on a table with repetitions (AnovaRM averages them with aggregate_func).
    table = pd.DataFrame(make_table(3, {("adapt-in-evo", 0.3): 0.3}))
    cases = [(data, res, "Performance", "Subject", ["Time", "Metric"]),
             (table, stats.rm_anova(table), "distance", "robot", ["controller", "ground"])]
    for df, ours, dv, subject, within in cases:
        ref = AnovaRM(df, dv, subject, within=within, aggregate_func="mean").fit().anova_table
        for r, (_, s) in zip(ours["anova"], ref.iterrows()):
            assert (r["ddof1"], r["ddof2"]) == (s["Num DF"], s["Den DF"]), r["source"]
            assert r["F"] == pytest.approx(s["F Value"], rel=F_TOL), r["source"]
            assert r["p_unc"] == pytest.approx(s["Pr > F"], rel=F_TOL), r["source"]


def test_greenhouse_geisser_and_mauchly_match_hand_computation():
    # One set where one cell's robots spread far more than the others' (sphericity violated), one plain set.
    uneven = make_table(4, {("adapt-in-evo", 0.3): 0.5}, cell_sd=[[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    for table in (uneven, make_table(5)):
        res = stats.rm_anova(table)
        wide = stats.cell_means(table).pivot(index="robot", columns=["controller", "ground"], values="distance")
        wide = wide[[(c, g) for c in CONTROLLERS for g in GROUNDS]].to_numpy()
        n = wide.shape[0]
        contrasts = {"ground": np.kron(np.full((2, 1), 1 / np.sqrt(2)), orthonormal_contrasts(3)),
                     "controller * ground": np.kron(orthonormal_contrasts(2), orthonormal_contrasts(3))}
        for source, c in contrasts.items():
            r = row(res, source)
            m = c.T @ np.cov(wide, rowvar=False) @ c
            d = m.shape[0]
            eps = np.trace(m) ** 2 / (d * np.trace(m @ m))
            assert 1 / r["ddof1"] <= r["eps"] <= 1 and r["eps"] == pytest.approx(eps, rel=1e-10)
            assert (r["ddof1_gg"], r["ddof2_gg"]) == pytest.approx((eps * r["ddof1"], eps * r["ddof2"]))
            assert r["p_gg"] >= r["p_unc"] or r["F"] < GG_SAME_P_BELOW_F
            assert r["p_gg"] == pytest.approx(scipy.stats.f.sf(r["F"], eps * r["ddof1"], eps * r["ddof2"]))
            w = np.linalg.det(m) / (np.trace(m) / d) ** d
            chi2 = -(n - 1 - (2 * d**2 + d + 2) / (6 * d)) * np.log(w)
            s = res["sphericity"][source]
            assert (s["W"], s["chi2"], s["dof"]) == (pytest.approx(w), pytest.approx(chi2), 2)
            assert s["p"] == pytest.approx(scipy.stats.chi2.sf(chi2, 2))
        assert row(res, "controller")["eps"] is None and row(res, "controller")["p_gg"] is None
    inter = row(stats.rm_anova(uneven), "controller * ground")
    assert inter["eps"] < 0.7 and inter["p_gg"] > inter["p_unc"]  # the uneven set does get corrected
    assert not stats.rm_anova(uneven)["sphericity"]["controller * ground"]["spherical"]


def test_studentized_residuals_normality_and_outliers():
    table = make_table(6)
    big = (table["robot"] == 4) & (table["controller"] == "adapt-in-evo") & (table["ground"] == 0.5)
    table["distance"] = table["distance"] + 2.0 * big  # one robot-cell 2 m off
    res = stats.rm_anova(table)
    # Closed form for the balanced additive model: e = y - robot mean - cell mean + grand mean,
    # leverage h = 1/n + 1/k - 1/(nk), df = (n-1)(k-1), deleted-residual studentization.
    cells = stats.cell_means(table)
    y = cells.pivot(index="robot", columns=["controller", "ground"], values="distance")
    n, k = y.shape
    e = y - y.mean(axis=1).to_numpy()[:, None] - y.mean(axis=0).to_numpy()[None, :] + y.to_numpy().mean()
    df = (n - 1) * (k - 1)
    r = e / np.sqrt((e.to_numpy() ** 2).sum() / df * (1 - (1 / n + 1 / k - 1 / (n * k))))
    t = r * np.sqrt((df - 1) / (df - r**2))
    flagged = {key: v for key, v in t.stack([0, 1]).items() if abs(v) > stats.OUTLIER_LIMIT}
    got = {(o["robot"], o["controller"], o["ground"]): o["residual"] for o in res["outliers"]}
    assert got.keys() == flagged.keys() and (4, "adapt-in-evo", 0.5) in got
    for key, v in flagged.items():
        assert got[key] == pytest.approx(v, rel=1e-9)
    ordered = t.stack([0, 1]).loc[list(zip(cells["robot"], cells["controller"], cells["ground"]))]
    sw = scipy.stats.shapiro(ordered.to_numpy())
    assert res["normality"]["W"] == pytest.approx(sw.statistic) and not res["normality"]["normal"]
    assert stats.rm_anova(make_table(6))["outliers"] == []


def test_bad_tables_raise_naming_the_problem():
    table = make_table(7, n_robots=4, repeats=2)
    with pytest.raises(ValueError, match="'ground'"):
        stats.cell_means({k: v for k, v in table.items() if k != "ground"})
    keep = ~((table["robot"] == 2) & (table["controller"] == "adapt-in-evo") & (table["ground"] == 0.5))
    with pytest.raises(ValueError, match=r"unbalanced design: robot 2 .*controller='adapt-in-evo', ground=0\.5"):
        stats.rm_anova({k: v[keep] for k, v in table.items()})
    for bad in (np.nan, np.inf):
        d = table["distance"].copy()
        d[13] = bad
        with pytest.raises(ValueError, match=rf"'distance'.*robot={table['robot'][13]}"):
            stats.rm_anova({**table, "distance": d})
    ground = table["ground"].astype(object)
    ground[0] = None
    with pytest.raises(ValueError, match="'ground': 1 missing"):
        stats.cell_means({**table, "ground": ground})
    with pytest.raises(ValueError, match="differ in length"):
        stats.cell_means({**table, "distance": table["distance"][:-1]})
    with pytest.raises(ValueError, match="'distance': must be numeric"):
        stats.cell_means({**table, "distance": table["distance"].astype(str)})
    with pytest.raises(ValueError, match="exactly two factors"):
        stats.rm_anova(table, within=("ground",))
    one_ground = table["ground"] == 0.3
    with pytest.raises(ValueError, match="'ground': needs at least 2 levels"):
        stats.rm_anova({k: v[one_ground] for k, v in table.items()})


def test_cell_means_averages_repetitions():
    # 2 robots x 2 controllers x 2 grounds, 1 to 3 repetitions per cell, rows shuffled, extra columns.
    rows = [  # robot, controller, ground, distance
        (0, "a", 0.3, 1.0), (0, "a", 0.3, 2.0), (0, "a", 0.3, 6.0),
        (0, "a", 0.9, 4.0),
        (0, "b", 0.3, 0.5), (0, "b", 0.3, 1.5),
        (0, "b", 0.9, 3.0), (0, "b", 0.9, 5.0),
        (1, "a", 0.3, 7.0),
        (1, "a", 0.9, 8.0), (1, "a", 0.9, 9.0),
        (1, "b", 0.3, 2.0), (1, "b", 0.3, 2.0), (1, "b", 0.3, 5.0),
        (1, "b", 0.9, 10.0),
    ]
    df = pd.DataFrame(rows, columns=["robot", "controller", "ground", "distance"])
    df["repeat"] = df.groupby(["robot", "controller", "ground"]).cumcount()
    df["note"] = "x"
    df = df.sample(frac=1.0, random_state=0)
    expected = pd.DataFrame({
        "robot": [0, 0, 0, 0, 1, 1, 1, 1],
        "controller": ["a", "a", "b", "b"] * 2,
        "ground": [0.3, 0.9] * 4,
        "distance": [3.0, 4.0, 1.0, 4.0, 7.0, 8.5, 3.0, 10.0],
    })
    got = stats.cell_means(df)
    assert list(got.columns) == ["robot", "controller", "ground", "distance"]
    pd.testing.assert_frame_equal(got, expected, check_dtype=False)
    pd.testing.assert_frame_equal(stats.cell_means({c: df[c].to_numpy() for c in df}), got, check_dtype=False)


def test_format_anova_and_three_controllers():
    res = stats.rm_anova(make_table(8, {("adapt-in-evo", 0.3): 0.6}))
    text = stats.format_anova(res)
    for r in res["anova"]:
        assert f"| {r['source']} | {r['ddof1']}, {r['ddof2']} | {r['F']:.3f} |" in text
    inter = row(res, "controller * ground")
    assert f"{inter['ddof1_gg']:.3f}, {inter['ddof2_gg']:.3f}" in text
    assert "Mauchly" in text and "Shapiro" in text
    for s in res["simple_effects"]:
        assert f"| {s['ground']} |" in text and f"{s['T']:.3f}" in text
    # More than two controllers: a one-way RM ANOVA of controller per ground, checked against AnovaRM.
    three = pd.DataFrame(make_table(9, {("c", 0.3): 0.5}, controllers=("a", "b", "c")))
    res3 = stats.rm_anova(three)
    for s in res3["simple_effects"]:
        ref = AnovaRM(three[three["ground"] == s["ground"]], "distance", "robot", within=["controller"],
                      aggregate_func="mean").fit().anova_table.iloc[0]
        assert s["test"] == "rm anova" and (s["ddof1"], s["ddof2"]) == (2, 28)
        assert s["F"] == pytest.approx(ref["F Value"], rel=F_TOL)
        assert s["p_unc"] == pytest.approx(ref["Pr > F"], rel=F_TOL)
        assert s["p"] >= s["p_unc"] or s["F"] < GG_SAME_P_BELOW_F
    assert res3["simple_effects"][0]["p_holm"] < 0.01
    assert f"{res3['simple_effects'][0]['F']:.3f}" in stats.format_anova(res3)


def _sums_of_squares(y):
    """Sums of squares of the two-way repeated-measures model from a (subjects, a, b) array of cell means,
    by the textbook decomposition (each effect and its effect x subject error term), in float64 NumPy."""
    n, na, nb = y.shape
    g = y.mean()
    s = y.mean(axis=(1, 2))  # subjects
    a, b, ab = y.mean(axis=(0, 2)), y.mean(axis=(0, 1)), y.mean(axis=0)
    ya, yb = y.mean(axis=2), y.mean(axis=1)  # (n, a), (n, b): a subject's mean per level
    return {
        "a": (n * nb * np.sum((a - g) ** 2), nb * np.sum((ya - s[:, None] - a[None, :] + g) ** 2)),
        "b": (n * na * np.sum((b - g) ** 2), na * np.sum((yb - s[:, None] - b[None, :] + g) ** 2)),
        "a * b": (n * np.sum((ab - a[:, None] - b[None, :] + g) ** 2),
                  np.sum((y - ya[:, :, None] - yb[:, None, :] - ab[None] + s[:, None, None] + a[None, :, None]
                          + b[None, None, :] - g) ** 2)),
    }


def test_partial_eta_squared_is_the_effects_share_of_effect_plus_error_sums_of_squares():
    # Three controllers, so every effect has df1 > 1 (2, 2, 4), where F / (F + df2) is not the partial eta squared.
    controllers = ("a", "b", "c")
    table = make_table(10, {("c", 0.3): 0.5, ("b", 0.95): 0.3}, controllers=controllers)
    res = stats.rm_anova(table)
    cells = stats.cell_means(table)
    wide = cells.pivot(index="robot", columns=["controller", "ground"], values="distance")
    y = wide[[(c, g) for c in controllers for g in GROUNDS]].to_numpy().reshape(-1, len(controllers), len(GROUNDS))
    ss = _sums_of_squares(y)
    for source, key in (("controller", "a"), ("ground", "b"), ("controller * ground", "a * b")):
        r = row(res, source)
        effect, error = ss[key]
        assert r["ddof1"] > 1
        # The sums of squares are the ANOVA's: they give its F.
        assert r["F"] == pytest.approx((effect / r["ddof1"]) / (error / r["ddof2"]), rel=F_TOL), source
        assert r["np2"] == pytest.approx(effect / (effect + error), rel=1e-9), source
        assert abs(r["np2"] - r["F"] / (r["F"] + r["ddof2"])) > 1e-3  # the shortcut would differ here
    # The simple effects (one-way per ground) too: SS_controller / (SS_controller + SS_controller x robot).
    for k, s in enumerate(res["simple_effects"]):
        one = y[:, :, k]
        g, m_subj, m_lvl = one.mean(), one.mean(axis=1), one.mean(axis=0)
        effect = one.shape[0] * np.sum((m_lvl - g) ** 2)
        error = np.sum((one - m_subj[:, None] - m_lvl[None, :] + g) ** 2)
        assert s["np2"] == pytest.approx(effect / (effect + error), rel=1e-9), s["ground"]


def test_simple_effects_of_three_controllers_report_the_greenhouse_geisser_p():
    # Controller c's robots spread far more than a's and b's in every ground: sphericity is violated, the
    # correction matters (eps well below 1), and the p of each simple effect must be the corrected one.
    table = make_table(11, {("c", 0.3): 0.6, ("c", 0.5): 0.4, ("c", 0.95): 0.5}, controllers=("a", "b", "c"),
                       cell_sd=[[0.0, 0.0, 0.0], [0.05, 0.05, 0.05], [0.8, 0.8, 0.8]])
    res = stats.rm_anova(table)
    cells = stats.cell_means(table)
    contrasts = orthonormal_contrasts(3)
    for s in res["simple_effects"]:
        wide = cells[cells["ground"] == s["ground"]].pivot(index="robot", columns="controller", values="distance")
        m = contrasts.T @ np.cov(wide[["a", "b", "c"]].to_numpy(), rowvar=False) @ contrasts
        eps = np.trace(m) ** 2 / (2 * np.trace(m @ m))
        assert s["test"] == "rm anova" and eps < 0.75, (s["ground"], eps)
        assert s["eps"] == pytest.approx(eps, rel=1e-9)
        p_gg = scipy.stats.f.sf(s["F"], eps * s["ddof1"], eps * s["ddof2"])
        assert s["p"] == pytest.approx(p_gg, rel=1e-9)
        assert s["p_unc"] == pytest.approx(scipy.stats.f.sf(s["F"], s["ddof1"], s["ddof2"]), rel=1e-9)
        assert abs(s["p"] - s["p_unc"]) > 0.01 * s["p"]  # not vacuous: the two differ
    # Holm's step-down correction, by hand, of the corrected p's.
    p = np.array([s["p"] for s in res["simple_effects"]])
    order = np.argsort(p)
    holm = np.empty_like(p)
    holm[order] = np.minimum(1.0, np.maximum.accumulate(p[order] * (len(p) - np.arange(len(p)))))
    assert [s["p_holm"] for s in res["simple_effects"]] == pytest.approx(list(holm), rel=1e-9)


# ---------------------------------------------------------------------------------------------- across runs


@pytest.mark.parametrize("a, b, wins, losses, ties, p", [
    # By hand, two-sided at 1/2: p = sum of the binomial probabilities no larger than that of the count.
    ([3, 2, 5], [1, 1, 1], 3, 0, 0, 2 / 2**3),                 # 3 of 3: 0.25, the smallest p at S = 3
    ([1, 1, 1], [3, 2, 5], 0, 3, 0, 2 / 2**3),                 # 0 of 3: the same, two-sided
    ([3, 2, 0], [1, 1, 1], 2, 1, 0, 1.0),                      # 2 of 3: every outcome is as likely or less
    ([2, 2, 2, 2, 2, 0], [1] * 6, 5, 1, 0, (1 + 6 + 6 + 1) / 2**6),  # 5 of 6: 0.21875
    ([1.0] * 10, [0.0] * 10, 10, 0, 0, 2 / 2**10),             # 10 of 10: 0.00195
    # A tie counts as neither: 3 wins and 1 tie is 3 of 3 (0.25), not 3 of 4 (0.625) nor 4 of 4 (0.125).
    ([2, 2, 2, 1], [1, 1, 1, 1], 3, 0, 1, 2 / 2**3),
    ([1], [0], 1, 0, 0, 1.0),                                  # one run: p = 1 (the report says "n = 1")
])
def test_sign_test_counts_and_two_sided_p_by_hand(a, b, wins, losses, ties, p):
    t = stats.sign_test(a, b)
    assert (t["n"], t["wins"], t["losses"], t["ties"]) == (len(a), wins, losses, ties)
    assert t["p"] == pytest.approx(p, rel=1e-12)
    json.dumps(t, allow_nan=False)


def test_sign_test_of_all_ties_has_no_p_and_bad_input_is_named():
    assert stats.sign_test([0.5, 0.5], [0.5, 0.5]) == {"n": 2, "wins": 0, "losses": 0, "ties": 2, "p": None}
    with pytest.raises(ValueError, match="one value per run in each, got 3 and 2"):
        stats.sign_test([1, 2, 3], [1, 2])
    with pytest.raises(ValueError, match="b: 1 non-finite value.*run 1"):
        stats.sign_test([1, 2], [1, float("nan")])
    with pytest.raises(ValueError, match="a: need a non-empty 1-D"):
        stats.sign_test([], [])
    with pytest.raises(ValueError, match="a: must be numeric"):
        stats.sign_test(["far", "near"], [1, 2])


def test_run_summary_quartiles_by_linear_interpolation():
    # sorted 1, 2, 3, 4: q25 at rank 0.75 -> 1.75, median 2.5, q75 at rank 2.25 -> 3.25
    assert stats.run_summary([4, 1, 3, 2]) == {"n": 4, "median": 2.5, "q25": 1.75, "q75": 3.25, "min": 1.0, "max": 4.0}
    assert stats.run_summary([0.7]) == {"n": 1, "median": 0.7, "q25": 0.7, "q75": 0.7, "min": 0.7, "max": 0.7}
    with pytest.raises(ValueError, match="values: 1 non-finite value"):
        stats.run_summary([1.0, float("inf")])


def test_run_means_pairs_the_arms_by_run_and_names_an_unpaired_run():
    table = pd.DataFrame({
        "run": [0, 0, 0, 0, 1, 1, 1, 1],
        "arm": ["in", "in", "after", "after"] * 2,
        "ground": [0.3, 0.5] * 4,
        "distance": [1.0, 3.0, 2.0, 2.0, 5.0, 7.0, 0.0, 4.0],
    })
    wide = stats.run_means(table)
    assert list(wide.columns) == ["after", "in"] and list(wide.index) == [0, 1]
    assert wide.loc[0].tolist() == [2.0, 2.0] and wide.loc[1].tolist() == [2.0, 6.0]  # means by hand
    by_ground = stats.run_means(table, by=("ground",))
    assert by_ground.loc[(0.5, 1)].tolist() == [4.0, 7.0] and len(by_ground) == 4
    with pytest.raises(ValueError, match=r"unpaired runs: \{'run': 1, 'arm': 'after'\} has no rows"):
        stats.run_means(table[~((table["run"] == 1) & (table["arm"] == "after"))])
    with pytest.raises(ValueError, match="column 'distance': 1 non-finite value.*run=1"):
        stats.run_means(table.assign(distance=[1.0] * 7 + [float("nan")]))
    with pytest.raises(ValueError, match="no column 'run'"):
        stats.run_means(table.drop(columns="run"))


def test_interaction_row_and_its_p():
    res = stats.rm_anova(make_table(3, {("adapt-in-evo", 0.3): 0.9}))
    inter = stats.interaction(res)
    assert inter["source"] == "controller * ground"
    assert stats.effect_p(inter) == inter["p_gg"] is not None
    assert stats.effect_p(row(res, "controller")) == row(res, "controller")["p_unc"]  # 1 df: no correction
    assert stats.effect_p({"p_gg": 0.0, "p_unc": 0.2}) == 0.0  # a p of 0 is a p, not a missing one
    assert stats.interaction({"anova": [{"source": "ground"}]}) is None


def test_paired_effect_by_hand_and_runs_for_power_against_gpower():
    # Differences [1, 2, 3]: mean 2, sd 1, d_z 2, 95 % CI 2 -+ t(0.975, 2) / sqrt(3) with t = 4.302653 (the
    # Student's t quantile), paired t = 2 / (1 / sqrt 3) = 3.4641 on 2 df: two-sided p = 0.07418.
    e = stats.paired_effect([1.0, 2.0, 3.0], [0.0, 0.0, 0.0])
    assert e["n"] == 3 and e["mean"] == pytest.approx(2.0) and e["sd"] == pytest.approx(1.0) and e["dz"] == pytest.approx(2.0)
    half = 4.302653 / math.sqrt(3)
    assert e["ci"] == pytest.approx([2.0 - half, 2.0 + half], abs=1e-5)
    assert e["p"] == pytest.approx(0.07418, abs=1e-4)
    # Runs for 80 % power of a two-sided paired t-test at alpha 0.05 (G*Power 3.1's "means: difference
    # from constant (matched pairs)": d_z 0.5 -> 34, 0.8 -> 15, 0.2 -> 199), whatever the effect's sign.
    assert [stats.runs_for_power(dz) for dz in (0.5, 0.8, 0.2, -0.5)] == [34, 15, 199, 34]
    assert stats.runs_for_power(1e-4) is None  # beyond MAX_PLANNED_RUNS
    assert e["runs_for_power"] == stats.runs_for_power(2.0) >= 2
    one = stats.paired_effect([1.0], [0.5])  # one run: a mean, nothing else
    assert one["mean"] == pytest.approx(0.5) and one["ci"] is one["dz"] is one["p"] is one["runs_for_power"] is None
    flat = stats.paired_effect([1.0, 2.0], [0.0, 1.0])  # a constant difference: sd 0, a zero-width CI, no d_z
    assert flat["sd"] == 0.0 and flat["ci"] == pytest.approx([1.0, 1.0]) and flat["dz"] is None
    with pytest.raises(ValueError, match="a and b"):
        stats.paired_effect([1.0, 2.0], [1.0])


def test_holm_adjusts_the_defined_p_values_by_hand():
    # Holm by hand: sorted 0.01, 0.03, 0.04 of m = 3 -> 0.03, max(0.06, 0.03), max(0.04, 0.06); None stays out.
    assert stats.holm([0.04, None, 0.01, 0.03]) == pytest.approx([0.06, None, 0.03, 0.06])
    assert stats.holm([None]) == [None]
