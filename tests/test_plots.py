"""Tests of mjx_fable.plots: every figure writes a readable PNG and a CSV holding exactly the numbers
plotted (compared with the input traces at 1e-9, i.e. only the CSV's decimal round trip), bad inputs
raise ValueErrors that name the problem, and NaN (an exploded rollout) is drawn without crashing."""

import sys

import matplotlib
import matplotlib.image
import numpy as np
import pandas as pd
import pytest

from mjx_fable import plots

N = 50
TOL = 1e-9  # CSV floats are written with Python's shortest round-trip repr; 1e-9 leaves margin
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
CONTROLLERS = ("adapt_after_evo", "adapt_in_evo")


def _trace(seed: int, n: int = N) -> dict:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    theta_ref = 0.8 * np.sin(2 * np.pi * 0.5 * t[:, None] + np.arange(4) * np.pi / 2)
    q = theta_ref + 0.1 * rng.standard_normal((n, 4))
    u = 0.3 * rng.standard_normal((3, n, 4))
    share = np.abs(rng.standard_normal((n, 3)))
    share /= share.sum(axis=1, keepdims=True)
    return {
        "t": t, "theta_ref": theta_ref, "q": q, "torque": u.sum(axis=0), "u_fb": u[0], "u_lwpr": u[1], "u_pl": u[2],
        "share": share, "n_rfs": np.minimum(np.arange(n)[:, None] // 5 + np.arange(4), 16).astype(np.int32),
        "com_z": 0.11 + 0.005 * np.sin(3 * t) + 0.001 * rng.standard_normal(n),
        "com_vz": 0.015 * np.cos(3 * t), "friction": np.where(t < 2.5, 1.0, 0.5),
        "xy": np.stack([0.05 * t, 0.01 * t], axis=-1),
    }


@pytest.fixture
def traces():
    return {c: _trace(i) for i, c in enumerate(CONTROLLERS)}


def _check_png(path, min_width=300):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert img.shape[0] > 150 and img.shape[1] > min_width
    assert np.ptp(img[..., :3]) > 0  # something was drawn


def _written(paths, stem):
    assert [p.name for p in paths] == [f"{stem.name}.png", f"{stem.name}.csv"]
    _check_png(paths[0])
    df = pd.read_csv(paths[1])
    assert len(df) > 0
    return df


def test_user_backend_untouched_and_no_pyplot(traces, tmp_path):
    # As in a notebook whose user chose a backend: drawing neither switches it nor loads pyplot.
    # (Reading rcParams["backend"] itself would import pyplot to resolve "auto": use the private getter.)
    pyplot_before = "matplotlib.pyplot" in sys.modules
    before = matplotlib.rcParams._get_backend_or_none()
    matplotlib.use("svg")
    try:
        plots.tracking_error(traces, tmp_path / "e")
        assert matplotlib.rcParams._get_backend_or_none() == "svg"
        assert ("matplotlib.pyplot" in sys.modules) == pyplot_before
    finally:
        if before is not None:
            matplotlib.use(before)
        else:  # back to "not chosen yet", as it was
            dict.__setitem__(matplotlib.rcParams, "backend", matplotlib.rcsetup._auto_backend_sentinel)
    _check_png(tmp_path / "e.png")


def test_tracking_error_csv_is_mean_and_std_over_legs(traces, tmp_path):
    stem = tmp_path / "fig5_error"
    df = _written(plots.tracking_error(traces, stem), stem)
    assert list(df.columns) == ["controller", "t_s", "error_mean_rad", "error_q10_rad", "error_q90_rad", "error_std_rad"]
    for c, d in traces.items():
        sub = df[df.controller == c]
        err = np.abs(d["theta_ref"] - d["q"])
        np.testing.assert_allclose(sub.t_s, d["t"], rtol=0, atol=TOL)
        np.testing.assert_allclose(sub.error_mean_rad, np.mean(err, axis=1), rtol=0, atol=TOL)
        np.testing.assert_allclose(sub.error_std_rad, np.std(err, axis=1), rtol=0, atol=TOL)


def test_tracking_error_band_is_the_10_90_quantiles_and_never_below_zero(tmp_path, monkeypatch):
    # One leg far off, three on track: mean - std < 0, a band of an absolute error must not go there.
    t = np.arange(6) * 0.1
    theta_ref = np.zeros((6, 4))
    q = np.zeros((6, 4))
    q[:, 3] = np.linspace(0.2, 1.0, 6)
    q[:, 2] = 0.05
    drawn = []
    real_save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, frames, stem: drawn.append(fig) or real_save(fig, frames, stem))
    stem = tmp_path / "band"
    df = _written(plots.tracking_error({"a": {"t": t, "theta_ref": theta_ref, "q": q}}, stem), stem)
    # By hand: 4 sorted errors e0 <= .. <= e3; linear interpolation puts 10 % at 0.3 of the way e0 -> e1
    # and 90 % at 0.7 of the way e2 -> e3.
    e = np.sort(np.abs(q - theta_ref), axis=1)
    lo, hi = e[:, 0] + 0.3 * (e[:, 1] - e[:, 0]), e[:, 2] + 0.7 * (e[:, 3] - e[:, 2])
    np.testing.assert_allclose(df.error_q10_rad, lo, rtol=0, atol=TOL)
    np.testing.assert_allclose(df.error_q90_rad, hi, rtol=0, atol=TOL)
    assert (df.error_mean_rad - df.error_std_rad < 0).all()  # the case a ± std band gets wrong
    (band,) = [c for c in drawn[0].axes[0].collections if len(c.get_paths())]
    y = np.concatenate([p.vertices[:, 1] for p in band.get_paths()])
    assert y.min() >= 0 and y.min() == pytest.approx(lo.min()) and y.max() == pytest.approx(hi.max())


def test_contribution_ratios_csv(traces, tmp_path):
    stem = tmp_path / "fig5_share"
    df = _written(plots.contribution_ratios(traces, stem), stem)
    assert list(df.columns) == ["controller", "t_s", "module", "share"]
    for c, d in traces.items():
        for j, m in enumerate(("u_fb", "u_lwpr", "u_pl")):
            sub = df[(df.controller == c) & (df.module == m)]
            np.testing.assert_allclose(sub.share, d["share"][:, j], rtol=0, atol=TOL)
            np.testing.assert_allclose(sub.t_s, d["t"], rtol=0, atol=TOL)


def test_receptive_fields_csv(traces, tmp_path):
    stem = tmp_path / "rfs"
    df = _written(plots.receptive_fields(traces, stem), stem)
    assert list(df.columns) == ["controller", "t_s", "leg", "leg_name", "n_rfs"]
    assert list(df.leg_name.unique()) == ["lf", "rf", "lh", "rh"]
    for c, d in traces.items():
        for i in range(4):
            sub = df[(df.controller == c) & (df.leg == i + 1)]
            np.testing.assert_array_equal(sub.n_rfs, d["n_rfs"][:, i])


def test_limit_cycle_csv_with_and_without_reference(traces, tmp_path):
    stem = tmp_path / "cycle"
    df = _written(plots.limit_cycle(traces, stem, legs=(0, 2)), stem)
    assert list(df.columns) == ["controller", "source", "signal", "t_s", "leg1_rad", "leg3_rad"]
    assert set(df.source) == {"trace"}
    for c, d in traces.items():
        for sig in ("q", "theta_ref"):
            sub = df[(df.controller == c) & (df.signal == sig)]
            np.testing.assert_allclose(sub[["leg1_rad", "leg3_rad"]], d[sig][:, [0, 2]], rtol=0, atol=TOL)

    ref = {c: _trace(10 + i) for i, c in enumerate(CONTROLLERS)}
    df = _written(plots.limit_cycle(traces, stem, reference=ref), stem)
    for c, r in ref.items():
        sub = df[(df.controller == c) & (df.source == "reference")]
        assert set(sub.signal) == {"q"}
        np.testing.assert_allclose(sub[["leg1_rad", "leg2_rad"]], r["q"][:, :2], rtol=0, atol=TOL)


def test_com_phase_csv(traces, tmp_path):
    stem = tmp_path / "com"
    ref = {c: _trace(10 + i, n=30) for i, c in enumerate(CONTROLLERS)}  # a reference may be of another length
    df = _written(plots.com_phase(traces, ref, stem), stem)
    assert list(df.columns) == ["controller", "source", "t_s", "com_z_m", "com_vz_m_s"]
    for src, tr in (("trace", traces), ("reference", ref)):
        for c, d in tr.items():
            sub = df[(df.controller == c) & (df.source == src)]
            np.testing.assert_allclose(sub.com_z_m, d["com_z"], rtol=0, atol=TOL)
            np.testing.assert_allclose(sub.com_vz_m_s, d["com_vz"], rtol=0, atol=TOL)
    assert set(_written(plots.com_phase(traces, None, stem), stem).source) == {"trace"}


def test_friction_response_csv(traces, tmp_path):
    stem = tmp_path / "fig10"
    df = _written(plots.friction_response(traces, stem), stem)
    assert list(df.columns) == ["controller", "t_s", "x_m", "friction"]
    for c, d in traces.items():
        sub = df[df.controller == c]
        np.testing.assert_allclose(sub.x_m, d["xy"][:, 0], rtol=0, atol=TOL)
        np.testing.assert_allclose(sub.friction, d["friction"], rtol=0, atol=TOL)


def _grid_table():
    """3 robots x 2 controllers x 3 grounds x 2 repeats, distance = a known pattern."""
    rows = []
    for r in range(3):
        for c in ("adapt_after_evo", "adapt_in_evo"):
            for g in (0.95, 0.3, 0.5):  # not in numeric order: the figure sorts them
                for rep in range(2):
                    rows.append({"robot": r, "controller": c, "ground": g, "repeat": rep,
                                 "distance": 1.0 + r + 0.5 * (c == "adapt_in_evo") + g + 0.1 * rep})
    return pd.DataFrame(rows)


def test_grid_bars_cell_means_and_stars(tmp_path):
    table = _grid_table()
    stem = tmp_path / "fig6"
    effects = [{"ground": 0.3, "p": 0.0004}, {"ground": 0.5, "p": 0.03}]
    df = _written(plots.grid_bars(table, stem, simple_effects=effects), stem)
    assert list(df.columns) == ["ground", "controller", "n_robots", "n_trials", "distance_mean", "distance_std",
                                "p", "stars"]
    assert list(df.ground) == [0.3, 0.3, 0.5, 0.5, 0.95, 0.95]  # numeric order
    assert list(df.controller[:2]) == ["adapt_after_evo", "adapt_in_evo"]  # first appearance
    for _, row in df.iterrows():
        # by hand: robot r's cell mean = 1 + r + 0.5*[in] + g + 0.05; over r = 0, 1, 2: mean 2 + ..., std 1
        bonus = 0.5 * (row.controller == "adapt_in_evo")
        assert row.distance_mean == pytest.approx(2.0 + bonus + row.ground + 0.05, abs=TOL)
        assert row.distance_std == pytest.approx(1.0, abs=TOL)
        assert (row.n_robots, row.n_trials) == (3, 6)
    assert list(df.stars.fillna("")) == ["***", "***", "*", "*", "", ""]
    assert np.isnan(df.p.iloc[-1]) and df.p.iloc[0] == 0.0004


def test_grid_bars_per_robot_means_not_trial_means(tmp_path):
    # robot 0 has 3 repeats, robot 1 has 1: the bar is the mean of robot means (1 and 5), not of trials.
    table = {"robot": np.array([0, 0, 0, 1]), "controller": np.array(["a"] * 4), "ground": np.array(["ice"] * 4),
             "distance": np.array([0.0, 1.0, 2.0, 5.0])}
    df = _written(plots.grid_bars(table, tmp_path / "g"), tmp_path / "g")
    assert df.distance_mean.iloc[0] == pytest.approx(3.0, abs=TOL)
    assert df.distance_std.iloc[0] == pytest.approx(np.std([1.0, 5.0], ddof=1), abs=TOL)


def test_grid_bars_string_grounds_keep_first_appearance(tmp_path):
    t = _grid_table()
    t["ground"] = t["ground"].map({0.95: "high", 0.3: "low", 0.5: "medium"})
    # rows as stats.rm_anova's simple effects hold them: extra keys, and p = None where the test was degenerate
    effects = [{"ground": "low", "p": 0.2, "T": 1.1}, {"ground": "medium", "p": None, "T": None}]
    df = _written(plots.grid_bars(t, tmp_path / "g", effects), tmp_path / "g")
    assert list(df.ground.unique()) == ["high", "low", "medium"]
    assert list(df.stars.fillna("")) == ["", "", "n.s.", "n.s.", "n.s.", "n.s."]


def test_grid_bars_over_runs_draws_each_run_as_a_point(tmp_path):
    # The study's Figure 6 over S = 3 runs: the unit is the run (robot="run"), each run's mean over its
    # robots and repeats a dot; the bar is the mean of the three dots and its error bar their std.
    t = _grid_table()
    table = pd.concat([t.assign(run=s, distance=t.distance + s) for s in range(3)], ignore_index=True)
    stem = tmp_path / "fig6"
    df = _written(plots.grid_bars(table, stem, [{"ground": 0.5, "p": 0.25}], robot="run", points=True,
                                  title="3 runs"), stem)
    assert list(df.columns) == ["ground", "controller", "n_runs", "n_trials", "distance_mean", "distance_std",
                                "p", "stars", "series", "run"]
    bars, dots = df[df.series == "bar"], df[df.series == "point"]
    assert len(bars) == 6 and len(dots) == 18 and bars.run.isna().all()
    for _, d in dots.iterrows():
        # by hand: run s's cell mean = mean over robots 0-2 and repeats of (1 + r + 0.5*[in] + g + 0.1*rep) + s
        bonus = 0.5 * (d.controller == "adapt_in_evo")
        assert d.distance_mean == pytest.approx(2.0 + bonus + d.ground + 0.05 + d.run, abs=TOL)
        assert (d.n_runs, d.n_trials, np.isnan(d.p)) == (1, 6, True)
    for _, b in bars.iterrows():
        mine = dots[(dots.ground == b.ground) & (dots.controller == b.controller)].distance_mean
        assert b.distance_mean == pytest.approx(mine.mean(), abs=TOL)
        assert b.distance_std == pytest.approx(1.0, abs=TOL)  # runs 0, 1, 2 apart by 1 m: sample std 1
        assert (b.n_runs, b.n_trials) == (3, 18)
    assert list(bars.stars.fillna("")) == ["", "", "n.s.", "n.s.", "", ""]


def test_run_distribution_box_numbers_are_the_runs_quartiles(tmp_path):
    values = pd.DataFrame({"test": ["base"] * 8 + ["dynamic"] * 2, "arm": (["in"] * 4 + ["after"] * 4) + ["in", "after"],
                           "run": [0, 1, 2, 3] * 2 + [0, 0], "distance": [4.0, 1.0, 3.0, 2.0, 0.5, 0.5, 0.5, 0.9, 2.0, 1.0]})
    stem = tmp_path / "runs"
    df = _written(plots.run_distribution(values, stem), stem)
    assert list(df.columns) == ["test", "arm", "series", "run", "value"]
    box = df[(df.test == "base") & (df.arm == "in")].set_index("series").value
    # sorted 1, 2, 3, 4: quartiles by linear interpolation 1.75 / 2.5 / 3.25
    assert (box["median"], box["q25"], box["q75"], box["min"], box["max"]) == (2.5, 1.75, 3.25, 1.0, 4.0)
    runs = df[df.series == "run"]
    assert len(runs) == 10 and runs.sort_values(["test", "arm", "run"]).value.tolist() == \
        values.sort_values(["test", "arm", "run"]).distance.tolist()
    one = df[(df.test == "dynamic") & (df.arm == "after") & (df.series != "run")].value
    assert (one == 1.0).all() and len(one) == 5  # one run: every quantile is that run
    with pytest.raises(ValueError, match="1 repeated row.*test='dynamic', arm='in', run=0"):
        plots.run_distribution(pd.concat([values, values.iloc[[8]]]), tmp_path / "bad")
    with pytest.raises(ValueError, match=r"missing column\(s\) \['run'\]"):
        plots.run_distribution(values.drop(columns="run"), tmp_path / "bad")
    assert not list(tmp_path.glob("bad*"))


@pytest.mark.parametrize("p, label", [(0.0, "***"), (0.000999, "***"), (0.001, "**"), (0.00999, "**"),
                                      (0.01, "*"), (0.0499, "*"), (0.05, "n.s."), (0.7, "n.s."), (1.0, "n.s."),
                                      (float("nan"), "n.s."), (None, "n.s.")])
def test_stars_thresholds(p, label):
    assert plots.stars(p) == label


def test_fitness_curves_csv(tmp_path):
    rng = np.random.default_rng(3)
    curves = {"adapt_after_evo": np.maximum.accumulate(rng.random((5, 12)), axis=1),
              "adapt_in_evo": np.maximum.accumulate(rng.random((3, 8)), axis=1)}
    stem = tmp_path / "fitness"
    df = _written(plots.fitness_curves(curves, stem), stem)
    assert list(df.columns) == ["arm", "generation", "series", "run", "value"]
    for arm, y in curves.items():
        sub = df[df.arm == arm]
        runs = sub[sub.series == "run"]
        assert list(runs.generation[runs.run == 0]) == list(range(1, y.shape[1] + 1))
        np.testing.assert_allclose(runs.value.to_numpy().reshape(y.shape), y, rtol=0, atol=TOL)
        for name, q in (("median", 50), ("q25", 25), ("q75", 75)):
            np.testing.assert_allclose(sub[sub.series == name].value, np.percentile(y, q, axis=0), rtol=0, atol=TOL)
        assert sub[sub.series != "run"].run.isna().all()


def test_evolution_fitness_csv_and_one_line_pair_per_run(tmp_path, monkeypatch):
    rng = np.random.default_rng(5)
    best = rng.random((3, 7)) + 1.0
    mean = best - 0.5
    mean[1, 4] = np.nan  # unknown: a gap
    drawn = []
    real_save = plots._save
    monkeypatch.setattr(plots, "_save", lambda fig, frames, stem: drawn.append(fig) or real_save(fig, frames, stem))
    stem = tmp_path / "fitness"
    df = _written(plots.evolution_fitness(np.arange(7), best, mean, stem, title="tiny"), stem)
    assert list(df.columns) == ["run", "generation", "best", "mean"]
    for r in range(3):
        sub = df[df.run == r]
        assert list(sub.generation) == list(range(7))
        np.testing.assert_allclose(sub.best, best[r], rtol=0, atol=TOL)
        np.testing.assert_allclose(sub["mean"], mean[r], rtol=0, atol=TOL)
    ax = drawn[0].axes[0]
    assert len(ax.lines) == 6  # best and mean of each run
    np.testing.assert_allclose(ax.lines[2].get_ydata(), best[1])
    with pytest.raises(ValueError, match="generation"):
        plots.evolution_fitness(np.arange(6), best, mean, tmp_path / "bad")


def test_nan_is_drawn_as_a_gap(traces, tmp_path):
    bad = {k: v.astype(float) for k, v in traces["adapt_in_evo"].items()}
    for k in ("q", "theta_ref", "share", "n_rfs", "com_z", "com_vz", "xy", "friction"):
        bad[k][20:] = np.nan  # exploded at record 20
    tr = {"adapt_after_evo": traces["adapt_after_evo"], "adapt_in_evo": bad}
    plots.tracking_error(tr, tmp_path / "a")
    plots.contribution_ratios(tr, tmp_path / "b")
    plots.receptive_fields(tr, tmp_path / "c")
    plots.limit_cycle(tr, tmp_path / "d", reference=tr)
    plots.com_phase(tr, tr, tmp_path / "e")
    df = _written(plots.friction_response(tr, tmp_path / "f"), tmp_path / "f")
    assert df[df.controller == "adapt_in_evo"].x_m.isna().sum() == N - 20  # written as they are
    all_nan = {"x": {k: np.full_like(v, np.nan, dtype=float) for k, v in traces["adapt_in_evo"].items()}}
    plots.limit_cycle(all_nan, tmp_path / "g")
    plots.tracking_error(all_nan, tmp_path / "h")
    curves = {"arm": np.array([[1.0, np.nan, 2.0], [np.nan, np.nan, 3.0]])}
    df = _written(plots.fitness_curves(curves, tmp_path / "i"), tmp_path / "i")
    med = df[df.series == "median"].value.to_numpy()
    assert med[0] == 1.0 and np.isnan(med[1]) and med[2] == 2.5
    table = _grid_table()
    table.loc[0, "distance"] = np.nan
    df = _written(plots.grid_bars(table, tmp_path / "j"), tmp_path / "j")
    assert df.distance_mean.isna().sum() == 1  # robot 0's cell, hence its bar, is NaN; the others stand


def test_bad_traces_raise_value_errors(traces, tmp_path):
    stem = tmp_path / "x"
    with pytest.raises(ValueError, match="empty dict"):
        plots.tracking_error({}, stem)
    with pytest.raises(ValueError, match=r"'adapt_in_evo'.*missing key.*'q'"):
        plots.tracking_error({"adapt_in_evo": {k: v for k, v in traces["adapt_in_evo"].items() if k != "q"}}, stem)
    short = dict(traces["adapt_in_evo"], q=traces["adapt_in_evo"]["q"][:40])
    with pytest.raises(ValueError, match=r"\['q'\]: shape \(40, 4\), expected \(N, 4\) with N = 50"):
        plots.tracking_error({"c": short}, stem)
    with pytest.raises(ValueError, match=r"\['share'\]: shape \(50, 2\)"):
        plots.contribution_ratios({"c": dict(traces["adapt_in_evo"], share=np.zeros((N, 2)))}, stem)
    batched = dict(traces["adapt_in_evo"], t=np.zeros((2, N)))
    with pytest.raises(ValueError, match=r"\['t'\]: shape \(2, 50\), expected \(N,\)"):
        plots.com_phase({"c": batched}, None, stem)
    with pytest.raises(ValueError, match="no records"):
        plots.friction_response({"c": {"t": np.zeros(0), "xy": np.zeros((0, 2)), "friction": np.zeros(0)}}, stem)
    with pytest.raises(ValueError, match="not numeric"):
        plots.com_phase({"c": dict(traces["adapt_in_evo"], com_z=["a"] * N)}, None, stem)
    with pytest.raises(ValueError, match=r"reference: must have the same keys.*missing \['adapt_in_evo'\]"):
        plots.com_phase(traces, {"adapt_after_evo": traces["adapt_after_evo"]}, stem)
    with pytest.raises(ValueError, match="two different legs"):
        plots.limit_cycle(traces, stem, legs=(1, 1))
    with pytest.raises(ValueError, match=r"legs: indices must be ints in \[0, 4\)"):
        plots.limit_cycle(traces, stem, legs=(0, 4))
    assert not list(tmp_path.iterdir())  # nothing written by a refused call


def test_bad_tables_and_curves_raise_value_errors(tmp_path):
    stem = tmp_path / "x"
    table = _grid_table()
    with pytest.raises(ValueError, match=r"missing column\(s\) \['robot'\]"):
        plots.grid_bars(table.drop(columns="robot"), stem)
    with pytest.raises(ValueError, match="unequal length"):
        plots.grid_bars({"robot": [0, 1], "controller": ["a"], "ground": [1.0, 1.0], "distance": [1.0, 2.0]}, stem)
    with pytest.raises(ValueError, match="no rows"):
        plots.grid_bars(table.iloc[:0], stem)
    with pytest.raises(ValueError, match=r"ground 0\.7 is not in the table's grounds"):
        plots.grid_bars(table, stem, [{"ground": 0.7, "p": 0.01}])
    with pytest.raises(ValueError, match="keys 'ground' and 'p'"):
        plots.grid_bars(table, stem, [{"ground": 0.3}])
    with pytest.raises(ValueError, match="given twice"):
        plots.grid_bars(table, stem, [{"ground": 0.3, "p": 0.01}, {"ground": 0.3, "p": 0.02}])
    with pytest.raises(ValueError, match=r"p-value must lie in \[0, 1\]"):
        plots.grid_bars(table, stem, [{"ground": 0.3, "p": 1.5}])
    with pytest.raises(ValueError, match=r"table\['distance'\]: not numeric"):
        plots.grid_bars(table.assign(distance="far"), stem)
    with pytest.raises(ValueError, match="empty dict"):
        plots.fitness_curves({}, stem)
    with pytest.raises(ValueError, match=r"curves\['a'\]: shape \(5,\), expected \(n_runs, n_generations\)"):
        plots.fitness_curves({"a": np.zeros(5)}, stem)
    with pytest.raises(ValueError, match=r"curves\['a'\]: shape \(0, 5\) has no runs"):
        plots.fitness_curves({"a": np.zeros((0, 5))}, stem)
    assert not list(tmp_path.iterdir())


def test_accepts_a_rollout_trace_namedtuple(traces, tmp_path):
    from mjx_fable.rollout import Trace

    nt = Trace(**{f: traces["adapt_in_evo"].get(f, np.zeros(N)) for f in Trace._fields})
    _written(plots.tracking_error({"adapt_in_evo": nt}, tmp_path / "nt"), tmp_path / "nt")


def test_creates_the_output_folder(traces, tmp_path):
    paths = plots.receptive_fields(traces, tmp_path / "new" / "dir" / "rfs")
    assert all(p.exists() for p in paths)
