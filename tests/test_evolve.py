"""Evolution loop and CLI: a tiny run writes every output, an interrupted run resumes to the same
result as an uninterrupted one, invalid rollouts rank worst, bad input fails with a clear message."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.experimental import io_callback
from jax.extend.core import jaxprs_in_params

from _stubs import bowl, stub_problem, use_bowl
from mjx_fable import cli, config, evolve, experiments, genome, rollout, runfolder
from mjx_fable import problem as problem_lib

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
        f.write('{"generation": 2, "best_dis')  # and a line cut off by a kill in mid-write
    assert cli.main(["evolve", "--out", str(cut), "--resume"]) == 0
    return full, cut, interrupted_lines


def test_run_writes_all_outputs(runs):
    full, _, _ = runs
    for name in ("config.yaml", "generations.jsonl", "best_genome.json", "checkpoint.npz"):
        assert (full / name).is_file(), name
    rows = [json.loads(x) for x in (full / "generations.jsonl").read_text().splitlines()]
    assert [r["generation"] for r in rows] == [0, 1]
    for key in ("best_distance", "mean_distance", "std", "invalid", "wall_s", "best_so_far", "best_rmse_window",
                "n_rfs_max", "overflow", "not_told"):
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
        forward=jnp.zeros((4, 1)), distance_until_fall=jnp.array([[1.0], [jnp.nan], [0.5], [2.0]]), rmse=jnp.zeros((4, 1)), rmse_legs=jnp.zeros((4, 1, 4)),
        rmse_window=jnp.zeros((4, 1)), share=jnp.zeros((4, 1, 3)), share_window=jnp.zeros((4, 1, 3)),
        n_rfs_max=jnp.zeros((4, 1, 4), jnp.int32), n_overflow=jnp.zeros((4, 1, 4), jnp.int32),
        mean_abs_torque=jnp.zeros((4, 1)), max_abs_u_pl=jnp.zeros((4, 1)), max_abs_applied=jnp.zeros((4, 1)),
        min_up=jnp.ones((4, 1)), fallen=jnp.zeros((4, 1), bool),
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
        (["rollout.coupling=60"], "rollout.coupling"),
        (["evolve.strategy=xNES"], "evolve.strategy"),
        (["evolve.strategy=Open_ES", "evolve.population=5"], "Open_ES samples antithetic pairs"),
        (["evolve.learning_rate=0"], "evolve.learning_rate: must be > 0"),
        (["robot.cone=pyramidal", "variants.friction=[0.05]"], "variants.friction: friction 0.05 <= 0.05 with robot.cone=pyramidal"),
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


def _state_before_each_generation(problem, n_gen):
    """Replays a run's generations in-process: [(state before g, log of g)] for g < n_gen."""
    strategy = evolve.make_strategy(problem.cfg.evolve, problem.gspec.size)
    state = evolve.init_state(problem, strategy, jax.random.key(problem.cfg.evolve.seed))
    generation = evolve.make_generation(problem, strategy)
    out = []
    for _ in range(n_gen):
        new, log = generation(state)
        out.append((state, jax.device_get(log), new))
        state = new
    return out


def test_saved_best_genome_is_the_scored_vector_and_reevaluates_exactly(runs):
    full, _, _ = runs
    cfg = config.load(full / "config.yaml")
    problem = problem_lib.build_problem(cfg)
    history = _state_before_each_generation(problem, cfg.evolve.generations)
    rows = [json.loads(x) for x in (full / "generations.jsonl").read_text().splitlines()]
    assert [h[1].distance.max() for h in history] == [r["best_distance"] for r in rows]  # same run replayed
    g = int(np.argmax([r["best_distance"] for r in rows]))
    before, log, _ = history[g]
    i = int(np.argmax(log.distance[0]))
    saved = json.loads((full / "best_genome.json").read_text())["runs"][0]
    x_saved = genome.from_dict(problem.gspec, saved["params"])
    # Bit for bit: the JSON holds the float32 vector the generation decoded and scored.
    np.testing.assert_array_equal(np.asarray(x_saved, np.float32), log.x[0, i])
    np.testing.assert_array_equal(np.asarray(history[-1][2].best_x[0]), log.x[0, i])
    # Re-evaluated with the evolution's key, dtype and batch shape, it walks the logged distance exactly.
    k_eval = jax.random.split(before.key, 4)[2]
    x_all = jnp.asarray(log.x).at[0, i].set(jnp.asarray(x_saved, jnp.float32))
    params = jax.vmap(lambda xx: problem_lib.physical_population_to_params(problem, xx))(x_all)
    metrics, _ = jax.jit(jax.vmap(problem.evaluate, in_axes=(None, None, 0, 0)))(
        problem.model, problem.variants, params, jax.random.split(k_eval, cfg.evolve.n_runs))
    assert float(jnp.mean(metrics.distance[0, i])) == saved["distance_m"] == rows[g]["best_distance"]


def test_all_invalid_generation_keeps_the_strategy_and_the_cli_prints_nan(monkeypatch, tmp_path, capsys):
    cfg = config.load(None, TINY)
    all_bad = stub_problem(problem_lib.build_problem(cfg),
                           lambda params, p, v, key: (jnp.zeros((p, v)), jnp.ones((p, v), bool)))
    strategy = evolve.make_strategy(cfg.evolve, all_bad.gspec.size)
    state = evolve.init_state(all_bad, strategy, jax.random.key(0))
    new, log = evolve.make_generation(all_bad, strategy)(state)
    assert not bool(log.told[0])
    for a, b in zip(jax.tree.leaves(state.strategy), jax.tree.leaves(new.strategy)):
        np.testing.assert_array_equal(a, b)  # not told: mean, sigma, paths, covariance, counter unchanged
    assert float(new.best_fitness[0]) == np.inf and float(new.best_distance[0]) == 0.0
    # End to end through the CLI: no crash on the undefined RMSE, the log says what happened.
    monkeypatch.setattr(problem_lib, "build_problem", lambda c: all_bad)
    out = tmp_path / "bad"
    assert cli.main(["evolve", "--out", str(out), *TINY]) == 0
    err = capsys.readouterr().err
    assert "rmse nan" in err and "strategy not told" in err
    rows = [json.loads(x) for x in (out / "generations.jsonl").read_text().splitlines()]
    assert [r["not_told"] for r in rows] == [1, 1] and all(r["best_rmse"] is None for r in rows)
    assert all(r["invalid"] == cfg.evolve.population for r in rows)


def test_best_so_far_is_the_running_maximum(monkeypatch, tmp_path):
    # A stub whose every generation walks one metre farther than the last (a host counter), so a
    # best-so-far frozen at an early generation, or the last generation's best, would be caught.
    calls = []

    def count(_):
        calls.append(len(calls))
        return np.float32(len(calls))

    def distance(params, p, v, key):
        gen = io_callback(count, jax.ShapeDtypeStruct((), jnp.float32), params.cpg.omega[0, 0])
        return gen + 0.01 * params.cpg.omega[:, :1] * jnp.ones((p, v)), jnp.zeros((p, v), bool)

    cfg = config.load(None, [*TINY, "evolve.generations=4"])
    real = problem_lib.build_problem
    monkeypatch.setattr(problem_lib, "build_problem", lambda c: stub_problem(real(c), distance))
    out = tmp_path / "climb"
    evolve.run(cfg, out)
    rows = [json.loads(x) for x in (out / "generations.jsonl").read_text().splitlines()]
    best = [r["best_distance"] for r in rows]
    assert best[-1] > best[0] + 2.5  # later generations are certainly better
    assert [r["best_so_far"] for r in rows] == pytest.approx(list(np.maximum.accumulate(best)), rel=1e-6)


def test_the_best_so_far_survives_later_worse_generations(monkeypatch, tmp_path):
    # Generation g walks OFFSETS[g] m plus a small genome term (a host counter picks g): generation 0 is
    # the best, 1 the worst, and 2 beats 1, so a best taken from the last generation, or compared with
    # the last generation's best instead of the best so far, ends at generation 2's or 3's.
    offsets = (3.0, 0.0, 2.0, 1.0)
    calls = []

    def offset(_):
        calls.append(None)
        return np.float32(offsets[len(calls) - 1])

    def distance(params, p, v, key):
        off = io_callback(offset, jax.ShapeDtypeStruct((), jnp.float32), params.cpg.omega[0, 0])
        return off + 0.01 * params.cpg.omega[:, :1] * jnp.ones((p, v)), jnp.zeros((p, v), bool)

    cfg = config.load(None, [*TINY, f"evolve.generations={len(offsets)}"])
    real = problem_lib.build_problem
    monkeypatch.setattr(problem_lib, "build_problem", lambda c: stub_problem(real(c), distance))
    out = tmp_path / "ups_and_downs"
    result = evolve.run(cfg, out)
    rows = [json.loads(x) for x in (out / "generations.jsonl").read_text().splitlines()]
    best = [r["best_distance"] for r in rows]
    assert int(np.argmax(best)) == 0 and best[2] > best[1] + 1.0  # the landscape did what it should
    assert [r["best_so_far"] for r in rows] == pytest.approx([best[0]] * len(offsets), rel=1e-6)
    # The saved genome is generation 0's best individual, bit for bit, with its distance.
    saved = json.loads((out / "best_genome.json").read_text())["runs"][0]
    assert saved["distance_m"] == pytest.approx(best[0], rel=1e-6)
    assert float(result.best_distance[0]) == pytest.approx(best[0], rel=1e-6)
    ind = runfolder.load_individuals(out)
    first = int(np.argmax(ind["distance"][0, 0]))
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    np.testing.assert_array_equal(genome.from_dict(gspec, saved["params"]).astype(np.float32), ind["x"][0, 0, first])


def test_a_generation_with_one_invalid_rollout_is_told():
    # One invalid rollout (individual 0 on one variant) among valid ones: it ranks worst, but the run's
    # generation is told to the strategy as usual (only a generation with no valid rollout is not).
    cfg = config.load(None, TINY)

    def one_bad(params, p, v, key):
        d, _ = bowl(params, p, v, key)
        return d, jnp.zeros((p, v), bool).at[0, 0].set(True)

    problem = stub_problem(problem_lib.build_problem(cfg), one_bad)
    strategy = evolve.make_strategy(cfg.evolve, problem.gspec.size)
    state = evolve.init_state(problem, strategy, jax.random.key(0))
    new, log = evolve.make_generation(problem, strategy)(state)
    np.testing.assert_array_equal(log.invalid[0], [True] + [False] * (cfg.evolve.population - 1))
    assert bool(log.told[0])
    assert not np.array_equal(np.asarray(new.strategy.mean), np.asarray(state.strategy.mean))  # it moved
    assert int(new.strategy.generation_counter[0]) == int(state.strategy.generation_counter[0]) + 1
    assert float(new.best_distance[0]) == pytest.approx(float(np.max(log.distance[0, 1:])))  # a valid one


def test_each_run_and_generation_draws_its_own_noise():
    # A stand-in whose distances are a function of the evaluation key alone: S runs sharing one key would
    # score identically, and so would a generation reusing the last one's.
    cfg = config.load(None, [*TINY, "evolve.n_runs=3"])
    problem = stub_problem(problem_lib.build_problem(cfg),
                           lambda params, p, v, key: (jax.random.uniform(key, (p, v)), jnp.zeros((p, v), bool)))
    strategy = evolve.make_strategy(cfg.evolve, problem.gspec.size)
    generation = evolve.make_generation(problem, strategy)
    state = evolve.init_state(problem, strategy, jax.random.key(0))
    state, first = generation(state)
    _, second = generation(state)
    d1, d2 = np.asarray(first.distance), np.asarray(second.distance)  # (S, P)
    for a in range(3):
        for b in range(a):
            assert not np.any(np.isclose(d1[a], d1[b])), (a, b)
    assert not np.any(np.isclose(d1, d2))


@pytest.mark.parametrize("strategy", sorted(set(config.STRATEGIES) - {"RandomSearch"}))
def test_first_generation_spread_equals_sigma_init(strategy):
    # Each registered strategy samples N(mean, sigma_init^2 I) first: the spread of a large first
    # population around the initial mean is sigma_init (3 % is ~8 standard errors at 2000 x 17 samples).
    sigma = 0.3
    cfg = config.load(None, [f"evolve.strategy={strategy}", "evolve.population=2000", f"evolve.sigma_init={sigma}"])
    problem = problem_lib.build_problem(cfg)
    strat = evolve.make_strategy(cfg.evolve, problem.gspec.size)
    state = evolve.init_state(problem, strat, jax.random.key(1))
    params = evolve.strategy_params(strat, cfg.evolve)
    st0 = jax.tree.map(lambda a: a[0], state.strategy)
    z, _ = strat.ask(jax.random.key(2), st0, params)
    spread = float(jnp.std(z - problem_lib.initial_mean(cfg, problem.gspec)))
    assert spread == pytest.approx(sigma, rel=0.03), (strategy, spread)


def test_random_search_draws_uniformly_over_the_genome_bounds():
    # The baseline: every generation uniform over the normalised box, i.e. over every parameter's
    # Table 1/2 bounds, whatever sigma_init says (std of U[0, 1] = 1/sqrt(12); 3 % as above).
    cfg = config.load(None, ["evolve.strategy=RandomSearch", "evolve.population=2000"])
    problem = problem_lib.build_problem(cfg)
    strat = evolve.make_strategy(cfg.evolve, problem.gspec.size)
    state = evolve.init_state(problem, strat, jax.random.key(1))
    z, _ = strat.ask(jax.random.key(2), jax.tree.map(lambda a: a[0], state.strategy), evolve.strategy_params(strat, cfg.evolve))
    z = np.asarray(z)
    assert z.min() >= 0.0 and z.max() <= 1.0
    assert float(z.std()) == pytest.approx(1 / np.sqrt(12), rel=0.03) and float(z.mean()) == pytest.approx(0.5, abs=0.01)
    x = np.asarray(jax.vmap(lambda zi: genome.to_physical(problem.gspec, zi))(z))
    assert np.all(x >= np.asarray(problem.gspec.lower)) and np.all(x <= np.asarray(problem.gspec.upper))


def test_float64_evaluation_does_not_depend_on_the_batch(runs):
    full, _, _ = runs
    # Noise-free robots: a variant's noise key follows its index in the batch, so only without noise is the
    # same rollout at index 0 alone and at index 3 of a batch of 6 the same computation.
    cfg = config.load(full / "config.yaml")
    alone = experiments.evaluate_genome(cfg, full / "best_genome.json", [0.15], [0.0], [1.0], x64=True)
    batch = experiments.evaluate_genome(cfg, full / "best_genome.json", [0.1, 0.15, 0.2], [0.0] * 3, [0.3, 1.0], x64=True)
    assert alone["dtype"] == "float64"
    row = next(r for r in batch["rows"] if r["hip_damping"] == pytest.approx(0.15) and r["friction"] == 1.0)
    # Float64 rounding differences between the layouts stay ~1e-12, amplified by the contacts to ~1e-9
    # within 0.2 s (the float32 analogue moved a 6 s walk by 7 %).
    assert row["distance_mean"] == pytest.approx(alone["rows"][0]["distance_mean"], abs=1e-8)
    assert row["rmse_mean"] == pytest.approx(alone["rows"][0]["rmse_mean"], abs=1e-8)


SWEEP = """\
name: tiny_sweep
rollout: {duration: 0.2}
evolve: {generations: 2, population: 4, n_runs: 2}
arms:
  after_evo: {evolve: {evolve_pid: true}}
  in_evo: {evolve: {evolve_pid: false, population: 3}, rollout: {controller: pid+cerebellum}, cerebellum: {max_rfs: 8}}
"""


def test_sweep_of_two_arms_writes_every_arm_and_resumes_bit_for_bit(tmp_path):
    path = tmp_path / "sweep.yaml"
    path.write_text(SWEEP)
    sweep = config.load_sweep(path)
    assert [n for n, _ in sweep.arms] == ["after_evo", "in_evo"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert cli.main(["evolve", "--config", str(path), "--out", str(full)]) == 0

    def stop_after_first(done, total, rows):
        assert set(rows) == {"after_evo", "in_evo"}
        if done == 1:
            raise Interrupt

    with pytest.raises(Interrupt):
        evolve.run_sweep(sweep, cut, progress=stop_after_first)
    assert cli.main(["evolve", "--out", str(cut), "--resume"]) == 0  # finds out/sweep.yaml by itself

    sizes = {"after_evo": 17, "in_evo": 14}  # each arm keeps its own genome: no padding
    for arm in sizes:
        for name in ("config.yaml", "generations.jsonl", "best_genome.json"):
            assert (full / arm / name).is_file(), (arm, name)
        assert config.load(full / arm / "config.yaml") == sweep.arm(arm)  # each arm readable on its own
        runs = json.loads((full / arm / "best_genome.json").read_text())["runs"]
        assert len(runs) == 2 and all(len(r["params"]) == sizes[arm] for r in runs)
        a = (full / arm / "generations.jsonl").read_text().splitlines()
        b = (cut / arm / "generations.jsonl").read_text().splitlines()
        assert len(a) == 2 and [json.loads(x)["best_distance_per_run"] for x in a] == \
               [json.loads(x)["best_distance_per_run"] for x in b]
        # Every scored individual is logged (the resumed run too, without the generation cut short),
        # and the best genome is one of them, bit for bit.
        ind_a, ind_b = runfolder.load_individuals(full / arm), runfolder.load_individuals(cut / arm)
        assert ind_a["x"].shape == (2, 2, 4 if arm == "after_evo" else 3, sizes[arm])
        np.testing.assert_array_equal(ind_a["x"], ind_b["x"])
        np.testing.assert_array_equal(ind_a["distance"], ind_b["distance"])
        for r, rec in enumerate(runs):
            best = genome.from_dict(genome.genome_spec(evolve_pid=arm == "after_evo"), rec["params"]).astype(np.float32)
            top, dist, _ = runfolder.top_individuals(full / arm, r, 2)
            np.testing.assert_array_equal(top[0], best)
            assert dist[0] == pytest.approx(rec["distance_m"], rel=1e-6) and dist[0] >= dist[-1]
    # Each arm runs its own controller: only the adapt-in-evo arm grows receptive fields.
    fields = {arm: [json.loads(x)["n_rfs_max"] for x in (full / arm / "generations.jsonl").read_text().splitlines()]
              for arm in sizes}
    assert fields["after_evo"] == [0, 0] and min(fields["in_evo"]) >= 1
    with np.load(full / "checkpoint.npz") as fa, np.load(cut / "checkpoint.npz") as fb:
        assert set(fa) == set(fb) and fa["in_evo/.strategy.mean"].shape == (2, 14)
        for k in fa:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


# A two-arm MJX sweep at a tiny batch and 3 control steps (the arms differ in controller, genome,
# population, runs and variants, the noisy robots making every rollout's key count; they share the robot
# and the duration, so they can share a scan).
# The feet alone collide: MJX compiles the SDF's 13 convex hulls slowly on a CPU (this test took 17 min
# with them under load), and the one scan's bookkeeping, not the contact, is what is tested here.
ONE_SCAN = {"name": "one_scan", "rollout": {"duration": 0.06}, "robot": {"backend": "mjx", "collision": "feet"},
            "evolve": {"generations": 1, "population": 3, "n_runs": 2},
            "arms": {"pid": {"evolve": {"evolve_pid": True},
                             "variants": {"hip_damping": [0.15, 0.25], "noise_level": [0.05, 0.1],
                                          "friction": [0.5, 1.0]}},
                     "cb": {"evolve": {"evolve_pid": False, "population": 2, "n_runs": 1},
                            "variants": {"noise_level": [0.05]},
                            "rollout": {"controller": "pid+cerebellum"}, "cerebellum": {"max_rfs": 8}}}}
# One scan steps every arm's robots as one flat batch where each arm's own scan steps its runs x
# individuals x variants: the same arithmetic in another layout, which XLA:CPU rounds differently (in
# float64 they differ by ~1e-11 after 3 control steps; in float32 the contact solver amplifies the same
# last bits to ~1e-4 m within them, as any change of batch layout does, docs/reliability.md). Hence
# float64 and this tolerance on the measured floats; what the strategies ask and keep (genomes, means,
# covariances, keys) and every count and flag are equal bit for bit.
ATOL_ONE_SCAN_X64 = 1e-8


def _scans_of_length(jaxpr, n: int) -> int:
    """How many `scan`s of `n` iterations a (closed) jaxpr holds, at any depth."""
    count = 0
    for eqn in jaxpr.eqns:
        count += eqn.primitive.name == "scan" and eqn.params["length"] == n
        for sub in jaxprs_in_params(eqn.params):
            count += _scans_of_length(sub, n)
    return count


def test_the_arms_of_an_mjx_sweep_step_in_one_scan_with_each_arms_own_results():
    with jax.enable_x64(True):
        sweep = config.sweep_from_data(ONE_SCAN, [], "the test sweep", "one_scan")
        problems = {n: problem_lib.build_problem(c) for n, c in sweep.arms}
        assert evolve.one_scan_problem(problems) is None
        strategies = {n: evolve.make_strategy(c.evolve, problems[n].gspec.size) for n, c in sweep.arms}
        states = {n: evolve.init_state(problems[n], strategies[n], jax.random.key(c.evolve.seed)) for n, c in sweep.arms}
        out = {}
        for one_scan in (True, False):
            traced = jax.jit(evolve.sweep_generation_fn(problems, strategies, one_scan)).trace(states)
            # One scan over the 3 control steps for both arms, or one per arm.
            assert _scans_of_length(traced.jaxpr.jaxpr, 3) == (1 if one_scan else 2)
            out[one_scan] = jax.device_get(traced.lower().compile()(states))
    for arm in ("pid", "cb"):
        (state, log), (state_ref, log_ref) = out[True][arm], out[False][arm]
        assert log.distance.shape == log_ref.distance.shape == ((2, 3) if arm == "pid" else (1, 2))
        for (path, a), b in zip(jax.tree_util.tree_flatten_with_path((state, log))[0], jax.tree.leaves((state_ref, log_ref))):
            name = f"{arm}{jax.tree_util.keystr(path)}"
            if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
                np.testing.assert_array_equal(jax.random.key_data(a), jax.random.key_data(b), err_msg=name)
            elif np.issubdtype(a.dtype, np.floating) and any(m in name for m in ("fitness", "distance", "rmse")):
                np.testing.assert_allclose(a, b, rtol=0, atol=ATOL_ONE_SCAN_X64, err_msg=name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)
        assert np.all(log.distance > 0)  # the robots moved
    # Each arm kept its own controller inside the shared scan: only the cerebellum grows fields.
    assert np.all(out[True]["pid"][1].n_rfs_max == 0) and np.all(out[True]["cb"][1].n_rfs_max >= 1)


@pytest.mark.parametrize("overrides, reason", [
    (["arms.cb.robot.timestep=0.001"], "robot.timestep differs"),
    (["arms.cb.robot.foot=sphere"], "robot.foot differs"),
    (["arms.cb.rollout.duration=0.08"], "rollout.duration differs"),
    (["robot.backend=native"], "the native engine steps each batch on the host"),
    (["arms.cb.evolve.shard=true"], "arms.cb.evolve.shard"),
])
def test_arms_that_cannot_share_a_scan_run_one_scan_each_and_say_why(overrides, reason, monkeypatch, tmp_path,
                                                                      capsys):
    sweep = config.sweep_from_data(ONE_SCAN, overrides, "the test sweep", "one_scan")
    assert reason in evolve.one_scan_problem({n: problem_lib.build_problem(c) for n, c in sweep.arms})

    def refuse(*a, **k):
        raise AssertionError("the arms were put in one scan")

    monkeypatch.setattr(rollout, "make_evaluate_arms", refuse)
    use_bowl(monkeypatch)  # the stub physics of each arm's own evaluation: nothing to compile
    results = evolve.run_sweep(sweep, tmp_path / "sweep")
    assert set(results) == {"pid", "cb"}
    err = capsys.readouterr().err
    if "native" in reason:  # the CPU's default: each arm on the host by design, nothing to note
        assert "own scan" not in err
    else:
        assert "sweep arms pid, cb: each arm's rollouts in its own scan, one after the other" in err and reason in err


def test_sweep_config_errors_name_the_arm(tmp_path, capsys):
    path = tmp_path / "sweep.yaml"
    path.write_text(SWEEP)
    with pytest.raises(config.ConfigError, match="arms.in_evo: evolve.population: must be >= 2"):
        config.load_sweep(path, ["arms.in_evo.evolve.population=1"])
    with pytest.raises(config.ConfigError, match="arms.nope: no such arm"):
        config.load_sweep(path, ["arms.nope.evolve.seed=1"])
    with pytest.raises(config.ConfigError, match="same evolve.generations"):
        config.load_sweep(path, ["arms.in_evo.evolve.generations=3"])
    assert config.load_sweep(path, ["evolve.seed=4"]).arm("in_evo").evolve.seed == 4
    assert config.load_sweep(path, ["name=renamed"]).name == "renamed"
    with pytest.raises(config.ConfigError, match="override arms.in_evo: expected arms.in_evo.section.key=value"):
        config.load_sweep(path, ["arms.in_evo=3"])
    with pytest.raises(config.ConfigError, match="arms.in_evo.name"):
        config.load_sweep(path, ["arms.in_evo.name=x"])
    for bad_name in ("a.b", "checkpoint"):
        other = tmp_path / f"{bad_name}.yaml"
        other.write_text(SWEEP.replace("in_evo:", f"{bad_name}:"))
        with pytest.raises(config.ConfigError, match=f"arms.{bad_name}: an arm name must be"):
            config.load_sweep(other)
    with pytest.raises(config.ConfigError, match="is a sweep"):
        config.load(path)
    assert cli.main(["evolve", "--config", str(path), "--out", str(tmp_path / "o"), "arms.after_evo.bogus.x=1"]) == 2
    assert "arms.after_evo: unknown config key bogus" in capsys.readouterr().err


def test_robust_fitness_options():
    """Beyond the paper: a drawn robot population inside the fitness, and a quantile score."""
    cfg = config.load(overrides=["variants.random_robots=5", "variants.random_seed=3", "variants.friction=[0.3,1.0]"])
    damping, noise = cfg.variants.robots()
    d_ref, n_ref = experiments.robot_population(5, seed=3)  # the robustness grid's population, same draw
    np.testing.assert_allclose(damping, d_ref, rtol=1e-6)
    np.testing.assert_allclose(noise, n_ref, rtol=1e-6)
    assert cfg.variants.n_robots == 5
    distance = jnp.asarray([[0.0, 1.0, 2.0, 3.0, 4.0], [2.0, 2.0, 2.0, 2.0, 2.0]])
    metrics = rollout.Metrics(*([None] * len(rollout.Metrics._fields)))._replace(
        distance=distance, distance_until_fall=distance, invalid=jnp.zeros_like(distance, bool))
    mean_fit, mean_d, _ = evolve._fitness(metrics, config.EvolveConfig())
    q_fit, q_d, _ = evolve._fitness(metrics, config.EvolveConfig(fitness="quantile", fitness_quantile=0.25))
    np.testing.assert_allclose(mean_d, [2.0, 2.0])
    np.testing.assert_allclose(q_d, [1.0, 2.0])  # numpy's linear quantile: the spread-out gait scores lower
    assert float(q_fit[1]) < float(q_fit[0]) and float(mean_fit[0]) == float(mean_fit[1])
    for bad, key in (("evolve.fitness=median", "evolve.fitness"), ("evolve.fitness_quantile=1.5", "fitness_quantile"),
                     ("variants.random_robots=-1", "random_robots"), ("variants.random_noise=[0.2,0.1]", "random_noise")):
        with pytest.raises(config.ConfigError, match=key):
            config.load(overrides=[bad])


def test_every_strategy_runs_as_an_arm_of_one_sweep_and_resumes(monkeypatch, tmp_path):
    # All registered strategies side by side (the strategies notebook's comparison), on the bowl stub:
    # every arm logs, checkpoints and resumes; random search logs no step size.
    from _stubs import use_bowl

    use_bowl(monkeypatch)
    path = tmp_path / "strategies.yaml"
    arms = {name: {"evolve": {"strategy": name}} for name in sorted(config.STRATEGIES)}
    path.write_text(json.dumps({"name": "strategies", "rollout": {"duration": 0.2},
                                "evolve": {"generations": 3, "population": 4, "n_runs": 2}, "arms": arms}))
    out = tmp_path / "sweep"
    assert cli.main(["evolve", "--config", str(path), "--out", str(out), "evolve.generations=2"]) == 0
    assert cli.main(["evolve", "--config", str(path), "--out", str(out), "--resume", "evolve.generations=2"]) == 0
    for name in config.STRATEGIES:
        rows = [json.loads(x) for x in (out / name / "generations.jsonl").read_text().splitlines()]
        assert [r["generation"] for r in rows] == [0, 1], name
        assert (rows[0]["std"] is None) == (name == "RandomSearch"), name
        assert len(rows[0]["best_distance_per_run"]) == 2


def test_fitness_draws_score_each_individual_over_independent_noise_draws_in_one_call(monkeypatch):
    # evolve.fitness_draws = R: the robots x frictions grid repeated R times (draw-major), each copy with its
    # own noise key, all in the generation's one evaluation call; an individual's distance is the mean over
    # the R draws, which differ (5 % encoder noise).
    cfg = config.load(None, [*TINY, "variants.noise_level=[0.05]", "evolve.fitness_draws=3"])
    problem = problem_lib.build_problem(cfg)
    assert problem.variants.hip_damping.shape == (3,) and problem_lib.generation_batch(cfg) == 4 * 3
    calls = []
    inner = problem.evaluate

    def counted(model, variants, params, key):
        calls.append(variants.hip_damping.shape)
        return inner(model, variants, params, key)

    problem = problem._replace(evaluate=counted)
    strategy = evolve.make_strategy(cfg.evolve, problem.gspec.size)
    state = evolve.init_state(problem, strategy, jax.random.key(0))
    _, log = evolve.make_generation(problem, strategy)(state)
    assert calls == [(3,)]  # traced once: one call over individuals x 3 draws (vmapped over the runs)
    ask, _ = evolve._ask_tell(problem, strategy)
    asked = ask(state)
    per_draw, _ = inner(problem.model, problem.variants, jax.tree.map(lambda a: a[0], asked.params), asked.keys[0])
    d = np.asarray(per_draw.distance)  # (P, 3)
    assert np.all(np.ptp(d, axis=1) > 0), d  # the draws differ
    np.testing.assert_allclose(np.asarray(log.distance[0]), d.mean(axis=1), rtol=1e-5)
    with pytest.raises(config.ConfigError, match="evolve.fitness_draws=2 .*no.*noise"):
        config.load(None, [*TINY, "evolve.fitness_draws=2"])  # a noise-free robot: every draw one rollout
    for bad in ("0", "1001", "1.5", "true"):
        with pytest.raises(config.ConfigError, match="evolve.fitness_draws"):
            config.load(None, [*TINY, "variants.noise_level=[0.05]", f"evolve.fitness_draws={bad}"])
