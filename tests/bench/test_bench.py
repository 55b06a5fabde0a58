"""`mjx-fable bench` smoke test: the CLI reaches bench.main, which writes a JSON document with the
metadata, config and per-batch results that BENCHMARKS.md is built from.

Only the native MuJoCo part runs here: each JAX part costs ~20-30 s of XLA compilation on this CPU,
and rollout.make_evaluate is already covered by test_rollout.py; the timed JAX paths are exercised by
the recorded benchmark runs (benchmarks/*.json)."""

import json

import pytest

from mjx_fable import bench, cli, robot
from mjx_fable.bench import common, settings
from mjx_fable import config as config_lib


def test_bench_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    args = cli.build_parser().parse_args(
        ["bench", "--batches", "1,2", "--steps", "2", "--repeats", "3",
         "--skip", "rollout,mjx_step,generation", "--out", str(out)]
    )
    assert bench.main(args) == 0
    doc = json.loads(out.read_text())
    assert {"schema", "meta", "config", "results", "generation", "latency_b1"} <= doc.keys()
    assert {"jax_backend", "device_kind", "cpu_count", "versions", "native_threads"} <= doc["meta"].keys()
    c = doc["config"]
    rc = robot.RobotConfig()  # the bench runs the default robot
    assert (c["steps"], c["substeps"], c["timestep"]) == (2, rc.substeps, rc.timestep)
    assert c["physics_steps"] == 2 * rc.substeps and c["batches"] == [1, 2]
    assert [r["batch"] for r in doc["results"]] == [1, 2]
    for r in doc["results"]:
        native = r["native"]
        assert native["finite"] and len(native["wall_samples_s"]) == 3
        assert native["physics_steps_per_s"] > 0
    assert doc["latency_b1"]["us_per_physics_step_native"] > 0
    assert doc["generation"] is None


def test_bench_rejects_bad_batches():
    with pytest.raises(config_lib.ConfigError, match="--batches"):
        common.parse_batches("1,x")


def test_bench_backends_part_times_both_backends(tmp_path):
    out = tmp_path / "backends.json"
    args = cli.build_parser().parse_args(["bench", "--part", "backends", "--batches", "2", "--steps", "3",
                                          "--repeats", "1", "--gen-population", "0", "--out", str(out)])
    assert bench.main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["part"] == "backends" and doc["paper_generation"] is None
    (r,) = doc["results"]
    assert r["batch"] == 2 and r["native_speedup"] > 0
    for backend in ("mjx", "native"):
        assert r[backend]["invalid"] == 0 and r[backend]["us_per_control_step"] > 0
    # The two backends simulate the same gaits: after 3 steps they stand within a millimetre.
    assert abs(r["mjx"]["mean_distance_m"] - r["native"]["mean_distance_m"]) < 1e-3
    assert cli.main(["bench", "--show", str(out)]) == 0


def test_bench_warm_start_part_reports_cold_and_warm(tmp_path):
    out = tmp_path / "warm.json"
    args = cli.build_parser().parse_args(["bench", "--part", "warm-start", "--steps", "2", "--gen-population", "2",
                                          "--out", str(out), "robot.backend=native"])
    assert bench.main(args) == 0
    runs = json.loads(out.read_text())["runs"]
    assert [r["label"] for r in runs] == ["cold", "warm"]
    assert all(r["compile_s"] > 0 and r["trace_lower_s"] > 0 and r["process_wall_s"] > 0 for r in runs)


def test_settings_foot_shapes_change_the_contacts():
    box = settings.constraint_counts(robot.load_model(robot.RobotConfig()))
    sphere = settings.constraint_counts(robot.load_model(robot.RobotConfig(foot="sphere")))
    no_torso = settings.constraint_counts(robot.load_model(robot.RobotConfig(foot="sphere", torso_contact=False)))
    assert box["contacts"] == 16 and sphere["contacts"] == 4  # 4 per foot box, 1 per sphere, standing
    assert sphere["constraint_rows"] < box["constraint_rows"] and no_torso["contacts"] == 4
    names = [name for name, _ in settings.SETTINGS]
    assert names[0] == "box elliptic 8/8" and len(set(names)) == len(names)


def test_bench_part_all_runs_every_part_into_its_own_file(tmp_path, monkeypatch):
    calls = []

    def fake_other(args, part, batches, steps, repeats):  # the JAX-heavy parts, recorded instead of run
        calls.append((part, args.out, batches))
        return 0

    monkeypatch.setattr(bench, "_main_other", fake_other)
    out = tmp_path / "b.json"
    args = cli.build_parser().parse_args(["bench", "--part", "all", "--batches", "2", "--steps", "2", "--repeats", "1",
                                          "--skip", "rollout,mjx_step,generation", "--out", str(out)])
    assert bench.main(args) == 0
    assert (tmp_path / "b_throughput.json").is_file()  # the throughput part itself ran (native only)
    assert [(p, o) for p, o, _ in calls] == [(p, str(tmp_path / f"b_{p}.json")) for p in ("warm-start", "settings", "backends", "sweep")]
    assert dict((p, b) for p, _, b in calls)["settings"] == [2, 1, 10]  # throughput batch, then latency


def test_bench_bad_settings_index_and_bad_foot_are_named(tmp_path):
    args = cli.build_parser().parse_args(["bench", "--part", "settings", "--settings", "0,99", "--out",
                                          str(tmp_path / "s.json")])
    with pytest.raises(config_lib.ConfigError, match=r"--settings: indices must lie in \[0, 8\), got \[99\]"):
        bench.main(args)
    with pytest.raises(config_lib.ConfigError, match="robot.foot"):
        config_lib.load(None, ["robot.foot=cube"])


def test_bench_sweep_part_times_real_generations_and_projects_them(tmp_path):
    out = tmp_path / "sweep.json"
    args = cli.build_parser().parse_args(["bench", "--part", "sweep", "--seeds", "1", "--backends", "native",
                                          "--horizon", "0.1", "--generations", "2", "--out", str(out),
                                          "evolve.population=4", "cerebellum.max_rfs=8"])
    assert bench.main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["part"] == "sweep" and doc["config"]["paper_generations"] == 16
    (r,) = doc["results"]
    assert doc["config"]["overrides"] == ["evolve.population=4", "cerebellum.max_rfs=8"]
    # The overrides reach every arm: 2 arms x 1 run x population 4.
    assert r["seeds_per_arm"] == 1 and r["batch"] == 2 * 4 and r["backend"] == "native" and r["auto_picks"] == "native"
    w = r["generation_wall_s"]
    assert len(w) == 2 and all(x > 0 for x in w)
    assert r["compile_s_est"] == pytest.approx(max(0.0, w[0] - w[1]))
    assert r["paper_sweep_s_projected"] == pytest.approx(r["compile_s_est"] + 16 * w[1] * 120.0 / 0.1)
    assert cli.main(["bench", "--show", str(out)]) == 0


@pytest.mark.parametrize("flags, message", [
    (["--backends", "gpu"], "--backends"), (["--seeds", "0"], "--seeds"), (["--horizon", "0"], "--horizon"),
    (["--generations", "1"], "--generations"),
])
def test_bench_sweep_bad_arguments_are_named(tmp_path, flags, message):
    args = cli.build_parser().parse_args(["bench", "--part", "sweep", *flags, "--out", str(tmp_path / "s.json")])
    with pytest.raises(config_lib.ConfigError, match=message):
        bench.main(args)


def test_bench_crossing_part_splits_a_native_step(tmp_path):
    """`--part crossing` at B = 1 over a few control steps: every column is timed, the physics columns
    replay the rollout's own steps (its last state, bit for bit), the crossing is the rollout less the
    physics and the controller, and the empty callback costs less than the rollout that holds one such
    callback and the physics besides."""
    out = tmp_path / "crossing.json"
    args = cli.build_parser().parse_args(["bench", "--part", "crossing", "--batches", "1", "--steps", "20",
                                          "--repeats", "3", "--out", str(out)])
    assert bench.main(args) == 0
    doc = json.loads(out.read_text())
    c = doc["config"]
    assert doc["part"] == "crossing" and c["steps"] == 20 and c["batches"] == [1]
    assert {"robot.backend=native", "rollout.controller=pid"} <= set(c["overrides"])
    (r,) = doc["results"]
    ways = c["crossings"]
    assert "callback" in ways and set(ways) <= {"ffi", "callback"}
    names = [f"rollout_{w}" for w in ways] + ["physics", "host", "controller", "empty_callback"]
    for name in names:
        assert len(r[name]["wall_samples_s"]) == 3 and r[name]["us_per_control_step"] > 0, name
    for name in ("physics", "host"):
        assert r[name]["replays_rollout"], name
    for w in ways:
        assert r[f"rollout_{w}"]["invalid"] == 0
        us = r[f"rollout_{w}"]["us_per_control_step"]
        assert r[f"crossing_{w}_us"] == pytest.approx(us - r["physics"]["us_per_control_step"]
                                                      - r["controller"]["us_per_control_step"])
        assert r[f"crossing_{w}_share"] == pytest.approx(r[f"crossing_{w}_us"] / us)
    assert r["empty_callback"]["us_per_control_step"] < r["rollout_callback"]["us_per_control_step"]
    # Both ways step the same robots: the same distance, bit for bit.
    assert len({r[f"rollout_{w}"]["mean_distance_m"] for w in ways}) == 1
    assert cli.main(["bench", "--show", str(out)]) == 0


def test_bench_controller_part_times_both_controllers_alternately(tmp_path, capsys):
    """`--part controller` at B = 2 over a few control steps on native physics: both controllers timed
    the asked number of times, the ratios are the medians' ratios, the cerebellum grew fields and PID
    has none, and --show prints the row."""
    out = tmp_path / "controller.json"
    args = cli.build_parser().parse_args(["bench", "--part", "controller", "--batches", "2", "--steps", "10",
                                          "--repeats", "2", "--out", str(out), "robot.backend=native"])
    assert bench.main(args) == 0
    doc = json.loads(out.read_text())
    assert doc["part"] == "controller" and doc["config"]["batches"] == [2] and doc["config"]["steps"] == 10
    (r,) = doc["results"]
    assert r["physics"] == "native"
    pid, cb = r["pid"], r["pid+cerebellum"]
    for row in (pid, cb):
        assert len(row["wall_samples_s"]) == 2 and len(row["cpu_samples_s"]) == 2 and row["invalid"] == 0
        assert row["ms_per_control_step"] == pytest.approx(1e3 * row["wall_s"] / 10)
    assert r["ratio_wall"] == pytest.approx(cb["wall_s"] / pid["wall_s"])
    assert r["ratio_cpu"] == pytest.approx(cb["cpu_s"] / pid["cpu_s"])
    assert cb["n_rfs_max"] >= 1 and pid["n_rfs_max"] == 0
    capsys.readouterr()
    assert cli.main(["bench", "--show", str(out)]) == 0
    assert "| 2 | native |" in capsys.readouterr().out
