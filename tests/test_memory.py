"""Memory (mjx_fable.memory): the per-rollout estimate lies above what XLA measured (benchmarks/memory_*.json)
and the host estimate above what a test really keeps; batches that cannot fit are refused with one line
naming the key to lower, before anything is allocated; what the estimate misses (XLA's RESOURCE_EXHAUSTED,
a MemoryError) ends the CLI the same way."""

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_fable import cli, config, evolve, experiments, genome, memory, robot, rollout, runfolder

from mjx_fable import problem as problem_lib

ROOT = Path(__file__).resolve().parents[1]
GENOME = ROOT / "benchmarks" / "evolve_default_cpu"
HUGE = 10**12


def _one_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1 and err.rstrip().endswith(lines[0]) and "Traceback" not in err, err
    return lines[0]


def _measured_rows():
    for path in sorted((ROOT / "benchmarks").glob("memory_*.json")):
        for row in json.loads(path.read_text())["rows"]:
            yield pytest.param(row, id=f"{path.stem}-{row['controller']}-K{row['max_rfs']}-trace{row['trace_every']}")


@pytest.mark.parametrize("row", list(_measured_rows()))
def test_rollout_bytes_lies_above_what_xla_measured_and_within_3x(row):
    # As measured: MJX, the control period of the time (10 ms), the row's controller, horizon and trace.
    over = ["robot.backend=mjx", "robot.control_period=0.01", f"rollout.controller={row['controller']}",
            f"rollout.duration={row['seconds']}",
            f"rollout.trace_every={row['trace_every']}", "evolve.evolve_pid=false"]
    if row["max_rfs"]:
        over.append(f"cerebellum.max_rfs={row['max_rfs']}")
    cfg = config.load(None, over)
    spec = rollout.for_call(rollout.make_spec(cfg.robot, cfg.rollout, robot.load_model(cfg.robot), cfg.cerebellum), 1)
    est = memory.rollout_bytes(spec)
    measured = row["bytes_per_rollout"]  # XLA's memory analysis: the slope of the compiled program's bytes
    assert measured <= est <= 3 * measured, (est, measured)


def test_the_host_estimate_of_a_test_bounds_what_it_keeps():
    cfg = config.load(None, ["evolve.evolve_pid=false", "rollout.controller=pid+cerebellum", "cerebellum.max_rfs=8",
                             "robot.control_period=0.01"])  # the schedule's switches are whole 10 ms steps
    x = np.asarray(genome.genome_spec(evolve_pid=False).initial, np.float32)
    ctrl = experiments.Controller("a_long_controller_label/run12", "adapt_in_evo", 0, cfg, x)
    sched = ((0.0, 1.0), (0.04, 0.0), (0.07, 0.5))
    n, duration, trace_every = 2 * 2 * 3, 0.1, 2
    table, traces, _ = experiments.run_test([ctrl, ctrl._replace(label="b")], [0.15, 0.2], [0.0, 0.05], [sched], ["dyn"],
                                         repeats=3, duration=duration, window=(0.0, duration), seed=0,
                                         trace_every=trace_every, x64=True)
    # What it keeps, counted independently: every column and trace array, twice (per chunk and joined).
    kept = 2 * (sum(np.asarray(v).nbytes for v in table.values()) + sum(v.nbytes for v in traces.values()))
    records = int(round(duration / cfg.robot.control_period)) // trace_every
    est = n * (experiments.HOST_BYTES_PER_ROLLOUT + 3 * memory.trace_bytes(records, 8))
    assert kept <= est, (kept, est)
    # The dynamic ground's friction column names its schedule (render's --friction syntax), not its start.
    assert set(table["friction"]) == {"0:1,0.04:0,0.07:0.5"}


def test_an_evolution_that_cannot_fit_is_refused_naming_the_population(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["evolve", "--out", str(out), f"evolve.population={HUGE}"]) == 2
    line = _one_error(capsys)
    assert "evolve.population:" in line and "lower evolve.population" in line and "TB" in line, line
    assert not (out / "checkpoint.npz").exists() and not (out / "generations.jsonl").exists()
    # A sweep names the arm's key.
    assert cli.main(["evolve", "--config", str(ROOT / "configs" / "paper_both.yaml"), "--out", str(tmp_path / "sweep"),
                     f"arms.adapt_in_evo.evolve.population={HUGE}"]) == 2
    assert "lower arms.adapt_in_evo.evolve.population" in _one_error(capsys)


def test_the_refusal_follows_the_estimate_and_the_free_memory(monkeypatch):
    cfg = config.load(None, ["rollout.duration=0.2", "evolve.population=4"])
    arms = [runfolder.Arm("", cfg, Path("unused"))]
    problems = {"": problem_lib.build_problem(cfg)}
    batch = problem_lib.generation_batch(cfg)
    per = memory.rollout_bytes(problems[""].spec)
    monkeypatch.setattr(memory, "_host_available", lambda: batch * per)  # exactly enough
    evolve._check_memory(arms, problems, "native")
    monkeypatch.setattr(memory, "_host_available", lambda: batch * per - 1)
    with pytest.raises(config.ConfigError, match=f"{batch} rollouts"):
        evolve._check_memory(arms, problems, "native")


def test_a_sweep_counts_every_arm_of_the_generation_not_only_the_largest(monkeypatch):
    """The arms of a sweep step in one call: a generation fits only if all of them do. Here the largest
    arm alone fits, the three together do not."""
    cfgs = {name: config.load(None, ["rollout.duration=0.2", f"evolve.population={p}", f"name={name}"])
            for name, p in (("a", 8), ("b", 4), ("c", 4))}
    arms = [runfolder.Arm(name, cfg, Path("unused")) for name, cfg in cfgs.items()]
    problems = {name: problem_lib.build_problem(cfg) for name, cfg in cfgs.items()}
    per = memory.rollout_bytes(problems["a"].spec)
    total = sum(problem_lib.generation_batch(cfg) for cfg in cfgs.values()) * per
    monkeypatch.setattr(memory, "_host_available", lambda: total)  # exactly enough for all three
    evolve._check_memory(arms, problems, "native")
    monkeypatch.setattr(memory, "_host_available", lambda: total - per)  # the largest alone still fits
    with pytest.raises(config.ConfigError, match="arms.a.evolve.population: one generation of arm a \\(with the other "
                                                 "arms beside it\\)"):
        evolve._check_memory(arms, problems, "native")


def test_tests_that_cannot_fit_are_refused_before_they_are_built(tmp_path, capsys, monkeypatch):
    # The grid's robots are drawn only after the check: 1e9 of them would take minutes and gigabytes.
    assert cli.main(["evaluate", str(GENOME), "study.grid_robots=1000000000", "--experiment", "grid"]) == 2
    line = _one_error(capsys)
    assert "study.grid_robots:" in line and "lower study.grid_robots" in line, line
    # reproduce refuses it before evolving anything.
    out = tmp_path / "study"
    assert cli.main(["reproduce", "--scale", "quick", "--out", str(out), "study.grid_robots=1000000000"]) == 2
    assert "study.grid_robots:" in _one_error(capsys)
    assert not (out / "evolution").exists() and not (out / "study.yaml").exists()
    # One call of 1e11 repeats.
    assert cli.main(["evaluate", str(GENOME), "--repeats", "100000000000"]) == 2
    assert "lower --repeats" in _one_error(capsys)
    # A chunk that the host memory (10 GB here) holds as inputs and table but not as programs: study.max_batch.
    monkeypatch.setattr(memory, "_host_available", lambda: 10**10)
    assert cli.main(["evaluate", str(GENOME), "study.trace_every=0", "study.base_repeats=500000",
                     "study.max_batch=1000000", "--experiment", "base"]) == 2
    line = _one_error(capsys)
    assert "study.max_batch:" in line and "a chunk of 500,000 rollouts" in line, line


def test_what_the_estimate_misses_is_one_line_too(monkeypatch, tmp_path, capsys):
    def exhausted(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory allocating 4000000000000 bytes.\nmore")

    monkeypatch.setattr(experiments, "evaluate_genome", exhausted)
    assert cli.main(["evaluate", str(GENOME)]) == 2
    line = _one_error(capsys)
    assert "out of memory" in line and "RESOURCE_EXHAUSTED" in line and "lower --repeats" in line, line

    def no_memory(*args, **kwargs):
        raise MemoryError("Unable to allocate 7.28 TiB for an array")

    monkeypatch.setattr(evolve, "run", no_memory)
    assert cli.main(["evolve", "--out", str(tmp_path / "r")]) == 2
    assert "MemoryError" in (line := _one_error(capsys)) and "lower evolve.population" in line, line

    def other(*args, **kwargs):
        raise jax.errors.JaxRuntimeError("INTERNAL: something else")

    monkeypatch.setattr(evolve, "run", other)
    with pytest.raises(jax.errors.JaxRuntimeError):  # anything else keeps its traceback
        cli.main(["evolve", "--out", str(tmp_path / "r")])
