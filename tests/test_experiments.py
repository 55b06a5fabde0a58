"""The paper's tests after evolution (mjx_fable.experiments): the robot population, the flat batch of
rollouts and its chunking, the friction schedule inside a test, the representative rollout, and the
individuals log the adapt-after-evo selection reads."""

import dataclasses
import json

import numpy as np
import pytest

from mjx_fable import config, experiments, files, genome, robot, runfolder

DT = 0.01  # s, the control period these tests are written for (pinned in _controllers; the default is 20 ms)
CHUNK_ATOL = 1e-6


def _controllers(max_rfs=8):
    """Two adapt-in-evo controllers: Table 1's initial gait and a slightly changed one."""
    cfg = config.load(overrides=["evolve.evolve_pid=false", "rollout.controller=pid+cerebellum",
                                 f"cerebellum.max_rfs={max_rfs}", f"robot.control_period={DT}"])
    x = np.asarray(genome.genome_spec(evolve_pid=False).initial, np.float32)
    x2 = x.copy()
    x2[2] *= np.float32(1.05)  # omega
    return [experiments.Controller("a", "adapt_in_evo", 0, cfg, x), experiments.Controller("b", "adapt_in_evo", 0, cfg, x2)]


def test_robot_population_is_reproducible_from_its_seed():
    d1, n1 = experiments.robot_population(15, seed=3)
    d2, n2 = experiments.robot_population(15, seed=3)
    d3, _ = experiments.robot_population(15, seed=4)
    np.testing.assert_array_equal(d1, d2)
    np.testing.assert_array_equal(n1, n2)
    assert not np.allclose(d1, d3)
    assert d1.shape == n1.shape == (15,)
    assert np.all((0.08 <= d1) & (d1 <= 0.25)) and np.all((0.0 <= n1) & (n1 <= 0.10))  # the paper's ranges


def test_chunked_equals_unchunked_in_float64_shapes_and_determinism():
    ctrls = _controllers()
    args = dict(damping=[0.15, 0.22], noise=[0.0, 0.05], schedules=[((0.0, 1.0),), ((0.0, 0.3),)],
                ground_labels=[1.0, 0.3], repeats=2, duration=0.2, window=(0.1, 0.2), seed=5, trace_every=5, x64=True)
    whole, tr, _ = experiments.run_test(ctrls, **args)
    chunked, tr_c, _ = experiments.run_test(ctrls, max_batch=3, **args)  # 16 rollouts in chunks of 3 (last padded)
    again, _, _ = experiments.run_test(ctrls, **args)
    n = 2 * 2 * 2 * 2
    assert all(len(v) == n for v in whole.values())
    assert tr["q"].shape == (n, 4, 4) and tr["t"].shape == (n, 4)
    # Layout: controller, robot, ground, repeat.
    assert whole["controller"].tolist() == ["a"] * 8 + ["b"] * 8
    assert whole["robot"].tolist()[:8] == [0, 0, 0, 0, 1, 1, 1, 1]
    assert whole["ground"].tolist()[:4] == [1.0, 1.0, 0.3, 0.3] and whole["repeat"].tolist()[:2] == [0, 1]
    assert whole["friction"].tolist()[:4] == [1.0, 1.0, 0.3, 0.3]
    # Float64: only rounding-level layout differences (~1e-12), amplified by contacts over 0.2 s. On the
    # native backend (the CPU's default) MuJoCo's solver also stops at its tolerance (1e-8), so inputs
    # that differ in the last bit can end a step ~1e-8 apart (measured 1.8e-8 on q): 1e-6 covers both.
    for k in ("distance", "rmse", "rmse_window", "share_lwpr"):
        np.testing.assert_allclose(chunked[k], whole[k], rtol=0, atol=CHUNK_ATOL, err_msg=k)
    np.testing.assert_allclose(tr_c["q"], tr["q"], rtol=0, atol=CHUNK_ATOL)
    for k in whole:  # the same call again: the same numbers
        np.testing.assert_array_equal(again[k], whole[k], err_msg=k)
    # Noise-free robot 0: its repetitions are identical; the noisy robot 1's are not.
    d = whole["distance"].reshape(2, 2, 2, 2)
    assert np.all(d[:, 0, :, 0] == d[:, 0, :, 1]) and np.all(d[:, 1, :, 0] != d[:, 1, :, 1])
    assert np.all(whole["n_rfs_max"] >= 1) and not np.any(whole["invalid"])


def test_friction_schedule_switches_at_the_right_steps_and_controllers_share_noise():
    a, _ = _controllers()
    twin = a._replace(label="twin")
    sched = ((0.0, 1.0), (0.04, 0.0), (0.07, 0.5))
    table, tr, _ = experiments.run_test([a, twin], [0.19], [0.05], [sched], ["dyn"], repeats=2, duration=0.1,
                                     window=(0.04, 0.1), seed=0, trace_every=1)
    # Record i holds the state after control step i (t = (i + 1) dt), run at the friction in force at
    # (i + 0.5) dt: 1 for steps 0-3, 0 (floored to MIN_FRICTION) for 4-6, 0.5 from step 7 on.
    expected = np.array([1.0] * 4 + [robot.MIN_FRICTION] * 3 + [0.5] * 3, np.float32)
    for row in range(4):
        np.testing.assert_allclose(tr["friction"][row], expected, rtol=1e-6)
        np.testing.assert_allclose(tr["t"][row], DT * np.arange(1, 11), rtol=1e-5)
    # The same genome meets the same noise draws (paired comparison): identical rows; repeats differ.
    for k in ("distance", "rmse", "mean_abs_torque"):
        np.testing.assert_array_equal(table[k][:2], table[k][2:], err_msg=k)
    assert table["rmse"][0] != table["rmse"][1]
    with pytest.raises(config.ConfigError, match="pyramidal"):
        cone = dataclasses.replace(a.cfg, robot=robot.RobotConfig(cone="pyramidal"))
        experiments.run_test([a._replace(cfg=cone)], [0.15], [0.0], [sched], ["dyn"], 1, 0.1, (0.0, 0.1), 0)


def test_representative_is_the_robot_nearest_the_mean_and_its_median_repeat():
    rng = np.random.default_rng(0)
    rows = []
    offsets = {0: -0.5, 1: 0.02, 2: 0.6}  # robot 1 sits at the mean of every cell
    for c in ("x", "y"):
        for r, off in offsets.items():
            for g in (0.3, 0.95):
                for n, e in enumerate((-0.1, 0.001, 0.1)):
                    rows.append((c, r, g, n, 1.0 + off + e + (0.2 if c == "y" else 0.0) + rng.normal(0, 1e-4)))
    table = {k: np.asarray(v) for k, v in zip(("controller", "robot", "ground", "repeat", "distance"), zip(*rows))}
    best, picked = experiments.representative(table)
    assert best == 1
    assert set(picked) == {(c, g) for c in ("x", "y") for g in (0.3, 0.95)}
    for (c, g), i in picked.items():
        assert table["robot"][i] == 1 and table["controller"][i] == c and table["ground"][i] == g
        assert table["repeat"][i] == 1  # the repetition closest to the cell's mean


def test_top_individuals_are_best_first_unique_and_valid(tmp_path):
    def row(g, xs, ds, invalid):
        return {"generation": g, "x": [xs], "distance": [ds], "rmse": [[0.5] * len(ds)],
                "rmse_window": [[0.5] * len(ds)], "invalid": [invalid], "fallen": [[False] * len(ds)]}

    lines = [
        row(0, [[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]], [0.5, 0.9, 5.0], [False, False, True]),  # 5.0 is invalid
        row(1, [[2.0, 0.0], [4.0, 0.0], [5.0, 0.0]], [0.9, 0.7, None], [False, False, False]),  # a twin, a null
    ]
    (tmp_path / runfolder.INDIVIDUALS_FILE).write_text("".join(json.dumps(r) + "\n" for r in lines))
    x, d, g = runfolder.top_individuals(tmp_path, 0, 3)
    np.testing.assert_array_equal(x[:, 0], [2.0, 4.0, 1.0])
    np.testing.assert_allclose(d, [0.9, 0.7, 0.5])
    assert g.tolist() == [0, 1, 0]
    with pytest.raises(config.ConfigError, match="run 1"):
        runfolder.top_individuals(tmp_path, 1, 3)
    (tmp_path / runfolder.INDIVIDUALS_FILE).write_text('{"generation": 0, "x"\n')
    with pytest.raises(files.FileError, match="line 1"):
        runfolder.load_individuals(tmp_path)
    with pytest.raises(FileNotFoundError, match="individuals"):
        runfolder.load_individuals(tmp_path / "nowhere")


def test_auto_batch_fits_the_memory_it_is_given(monkeypatch):
    from mjx_fable import rollout

    cfg = _controllers()[0].cfg
    m = robot.load_model(cfg.robot)
    spec = rollout.for_call(rollout.make_spec(cfg.robot, cfg.rollout, m, cfg.cerebellum), 1)
    monkeypatch.setattr(experiments, "_available_bytes", lambda: 10**12)
    assert experiments.auto_batch(spec, 5000) == 5000  # plenty: the whole batch
    monkeypatch.setattr(experiments, "_available_bytes", lambda: 10**6)
    small = experiments.auto_batch(spec, 5000)
    assert isinstance(small, int) and 1 <= small < 5000
