"""Evolution loop and CLI: a tiny run writes every output, an interrupted run resumes to the same
result as an uninterrupted one, invalid rollouts rank worst, bad input fails with a clear message."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_fable import cli, config, evolve, rollout

TINY = ["name=tiny", "rollout.duration=0.2", "evolve.generations=2", "evolve.population=4"]


class Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("evolve")
    full, cut = base / "full", base / "cut"
    assert cli.main(["evolve", "--out", str(full), *TINY]) == 0

    cfg = config.load(None, TINY)

    def stop_after_first(done, total, row):
        if done == 1:
            raise Interrupt

    with pytest.raises(Interrupt):
        evolve.run(cfg, cut, progress=stop_after_first)
    interrupted_lines = (cut / "generations.jsonl").read_text().splitlines()
    # A crash between writing the log line and the checkpoint leaves a line the checkpoint does not
    # cover; resume must drop it, not keep a duplicate.
    with open(cut / "generations.jsonl", "a") as f:
        f.write(json.dumps({"generation": 1, "best_distance": -1.0}) + "\n")
    assert cli.main(["evolve", "--out", str(cut), "--resume"]) == 0
    return full, cut, interrupted_lines


def test_run_writes_all_outputs(runs):
    full, _, _ = runs
    for name in ("config.yaml", "generations.jsonl", "best_genome.json", "checkpoint.npz"):
        assert (full / name).is_file(), name
    rows = [json.loads(x) for x in (full / "generations.jsonl").read_text().splitlines()]
    assert [r["generation"] for r in rows] == [0, 1]
    for key in ("best_distance", "mean_distance", "std", "invalid", "wall_s", "best_so_far"):
        assert key in rows[0]
    best = json.loads((full / "best_genome.json").read_text())
    assert best["runs"][0]["distance_m"] == pytest.approx(rows[-1]["best_so_far"], rel=1e-5)
    assert set(best["runs"][0]["params"]) >= {"mu_front", "omega", "kp", "kd"}
    assert config.load(full / "config.yaml") == config.load(None, TINY)


def test_resume_continues_without_loss(runs):
    full, cut, interrupted = runs
    assert len(interrupted) == 1  # the interrupted run had logged exactly one generation
    a = [json.loads(x) for x in (full / "generations.jsonl").read_text().splitlines()]
    b = [json.loads(x) for x in (cut / "generations.jsonl").read_text().splitlines()]
    assert [r["generation"] for r in b] == [0, 1]
    for ra, rb in zip(a, b):  # the same computation on the same machine: bit-identical
        for key in ("best_distance", "mean_distance", "std", "best_so_far"):
            assert ra[key] == rb[key], key
    with np.load(full / "checkpoint.npz") as fa, np.load(cut / "checkpoint.npz") as fb:
        assert set(fa) == set(fb)
        for k in fa:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_fresh_run_refuses_existing_folder_and_resume_refuses_other_config(runs, capsys):
    full, _, _ = runs
    assert cli.main(["evolve", "--out", str(full), *TINY]) == 2
    assert "--resume" in capsys.readouterr().err
    assert cli.main(["evolve", "--out", str(full), "--resume", *TINY, "evolve.population=6"]) == 2
    assert "differs" in capsys.readouterr().err


def test_evaluate_command_on_saved_genome(runs, tmp_path, capsys):
    full, _, _ = runs
    out = tmp_path / "eval.json"
    code = cli.main(["evaluate", str(full), "--friction", "0.3,1.0", "--damping", "0.1,0.2", "--noise", "0.05",
                     "--repeats", "2", "--json", str(out)])
    assert code == 0
    res = json.loads(out.read_text())
    assert len(res["rows"]) == 4 and all(len(r["distance"]) == 2 for r in res["rows"])
    assert [r["friction"] for r in res["rows"]] == pytest.approx([0.3, 1.0, 0.3, 1.0])
    assert "distance" in capsys.readouterr().out


def test_invalid_rollouts_rank_worst():
    m = rollout.Metrics(
        distance=jnp.array([[1.0], [jnp.nan], [0.5], [2.0]]),
        forward=jnp.zeros((4, 1)), rmse=jnp.zeros((4, 1)), rmse_legs=jnp.zeros((4, 1, 4)),
        rmse_window=jnp.zeros((4, 1)), share=jnp.zeros((4, 1, 3)), share_window=jnp.zeros((4, 1, 3)),
        n_rfs_max=jnp.zeros((4, 1, 4), jnp.int32), n_overflow=jnp.zeros((4, 1, 4), jnp.int32),
        mean_abs_torque=jnp.zeros((4, 1)), min_up=jnp.ones((4, 1)), fallen=jnp.zeros((4, 1), bool),
        invalid=jnp.array([[False], [False], [False], [True]]),
    )
    fitness, distance, invalid = evolve._fitness(m)
    np.testing.assert_array_equal(invalid, [False, True, False, True])
    assert float(fitness[0]) == -1.0 and float(fitness[2]) == -0.5  # minimised: the sign flip
    assert float(fitness[1]) == float(fitness[3]) == evolve.INVALID_FITNESS
    assert int(jnp.argmax(fitness)) in (1, 3) and int(jnp.argmin(fitness)) == 0
    np.testing.assert_array_equal(distance, [1.0, 0.0, 0.5, 0.0])


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["evolve.generation=3"], "unknown config key evolve.generation"),
        (["bogus.x=1"], "unknown config key bogus"),
        (["evolve.population=ten"], "evolve.population: expected an integer"),
        (["evolve.population=1"], "evolve.population: must be >= 2"),
        (["robot.timestep=0.003"], "robot.control_period"),
        (["robot.iterations=0"], "robot.iterations"),
        (["rollout.duration=-1"], "rollout.duration"),
        (["variants.noise_level=[0.0, 0.1]"], "variants.hip_damping and variants.noise_level"),
        (["variants.friction=[7.0]"], "variants.friction"),
        (["evolve.strategy=PSO"], "evolve.strategy"),
        (["evolve.evolve_pid=1"], "evolve.evolve_pid: expected true/false"),
        (["evolve.generations"], "expected section.key=value"),
        (["rollout.trace_every=7"], "rollout.trace_every: must divide"),
        (["rollout.duration=0.001"], "rollout.duration: must be a whole number of control periods"),
        (["pid.kp=.nan"], "pid.kp: must be finite"),
        (["rollout.gamma=1000"], "rollout.gamma"),
        (["evolve.seed=100000000000000000000000"], "evolve.seed"),
        (["pid.kp=2.0"], "pid: the starting gains must lie in Table 2's bounds"),
    ],
)
def test_bad_config_fails_with_message_naming_the_key(overrides, message, capsys):
    assert cli.main(["evolve", "--out", "/nonexistent/never", *overrides]) == 2
    assert message in capsys.readouterr().err


def test_bad_files_fail_clearly(tmp_path, capsys):
    assert cli.main(["evolve", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert "config file not found" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("- just\n- a list\n")
    assert cli.main(["evolve", "--config", str(bad)]) == 2
    assert "mapping" in capsys.readouterr().err
    assert cli.main(["evolve", "--resume", "--out", str(tmp_path / "none")]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert cli.main(["evaluate", str(tmp_path / "nope.json")]) == 2
    assert "genome file not found" in capsys.readouterr().err


def test_several_runs_step_in_lockstep(tmp_path):
    """S = 2 strategy states in one jitted generation: both are logged, saved and evolve separately."""
    out = tmp_path / "s2"
    assert cli.main(["evolve", "--out", str(out), *TINY, "evolve.n_runs=2", "variants.noise_level=[0.05]"]) == 0
    rows = [json.loads(x) for x in (out / "generations.jsonl").read_text().splitlines()]
    assert all(len(r["best_distance_per_run"]) == 2 for r in rows)
    runs = json.loads((out / "best_genome.json").read_text())["runs"]
    assert [r["run"] for r in runs] == [0, 1] and runs[0]["params"] != runs[1]["params"]
    with np.load(out / "checkpoint.npz") as f:
        means = f[".strategy.mean"]
    assert means.shape[0] == 2 and not np.allclose(means[0], means[1])
