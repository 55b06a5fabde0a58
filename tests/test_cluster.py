"""One run over two processes (mjx_fable.cluster: jax.distributed, gloo collectives on this CPU): the same
evolution as one process, one folder and one log (process 0's); a process killed mid-run ends the other
with one line naming the way on, a resume over another number of processes is refused, and the resume
over two finishes the run as one process makes it. Each process is a real `mjx-fable evolve`; one test
does all of it, so the pair is started twice, not four times (each start imports and compiles)."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mjx_fable import cli, cluster
from mjx_fable.errors import EXIT_PEER_LOST

# A short sweep of the paper's two arms: PID alone and PID + cerebellum (whose float32 learning loop is what
# a batch layout could move), each arm's rollouts split over the processes.
SWEEP = str(Path(__file__).resolve().parents[1] / "configs" / "paper_both.yaml")
ARMS = ("adapt_after_evo", "adapt_in_evo")
TINY = ["--config", SWEEP, "rollout.duration=0.4", "evolve.generations=3", "evolve.population=5", "evolve.n_runs=2",
        "cerebellum.max_rfs=8"]
# The bound on a generation's mean distance between layouts; on this CPU the two agree exactly
# (native physics, each rollout alone; measured), so a split that mixed up rollouts fails it by far.
MEAN_ATOL_M = 1e-3
WAIT_S = 300  # a launch: imports, compiling, the run (both processes share the 2 cores)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(command, out, process_id: int, port: int, log, *extra, env=None):
    where = [] if command == ("evaluate",) else ["--out", str(out)]  # (evaluate writes only its --json)
    cmd = [sys.executable, "-m", "mjx_fable.cli", *command, *where, "--coordinator", f"127.0.0.1:{port}",
           "--num-processes", "2", "--process-id", str(process_id), *extra]
    e = {**os.environ, cluster.HEARTBEAT_ENV: "10", **(env or {})}  # short, with room for a loaded CI machine
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=e)


def _pair(tmp_path, name, *extra, env1=None, command=("evolve",), args=TINY):
    """Process 0 into tmp_path/name, process 1 told another folder (it must write none): (p0, p1, logs)."""
    port = _port()
    logs = (tmp_path / f"{name}_p0.log", tmp_path / f"{name}_p1.log")
    h0, h1 = (open(p, "w") for p in logs)
    p1 = _launch(command, tmp_path / f"{name}_not_written", 1, port, h1, *extra, *args, env=env1)
    p0 = _launch(command, tmp_path / name, 0, port, h0, *extra, *args)
    return p0, p1, logs


def _means(folder):
    """Per generation, both arms' mean distances (m)."""
    per_arm = [[json.loads(line)["mean_distance"] for line in (folder / arm / "generations.jsonl").read_text().splitlines()]
               for arm in ARMS]
    return list(zip(*per_arm))


def _best(folder):
    return [[r["params"] for r in json.loads((folder / arm / "best_genome.json").read_text())["runs"]] for arm in ARMS]


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    out = tmp_path_factory.mktemp("cluster") / "one"
    assert cli.main(["evolve", "--out", str(out), *TINY]) == 0
    return out


def test_two_processes_run_one_process_s_evolution_and_survive_a_kill(alone, tmp_path, capsys):
    # Process 1 is killed (SIGKILL) as it reaches its second generation's first exchange (one per arm): process 0 ends with
    # one line naming the way on, within a minute, the generation before the kill safe.
    p0, p1, (log0, _) = _pair(tmp_path, "run", env1={"MJX_FABLE_FAULT": "cluster:gather@3"})
    assert p1.wait(WAIT_S) == -9
    t_dead = time.monotonic()
    assert p0.wait(60) == EXIT_PEER_LOST
    assert time.monotonic() - t_dead < 60
    errors = [line for line in log0.read_text().splitlines() if "error:" in line]
    assert len(errors) == 1 and "resume the run with --resume and 2 processes" in errors[0].replace("Resume", "resume")
    run = tmp_path / "run"
    assert len(_means(run)) == 1
    # Over one process the resume is refused (another split rounds differently), with the count to use.
    capsys.readouterr()
    assert cli.main(["evolve", "--out", str(run), "--resume"]) == 2
    assert "started over 2 process(es) and is resumed over 1" in capsys.readouterr().err
    # Over two it finishes the run, and the run is the one a single process makes.
    q0, q1, (log0, log1) = _pair(tmp_path, "run", "--resume")
    assert q0.wait(WAIT_S) == 0 and q1.wait(WAIT_S) == 0, log0.read_text()[-2000:] + log1.read_text()[-2000:]
    assert len(_means(run)) == len(_means(alone)) == 3
    for a, b in zip(_means(alone), _means(run)):
        assert max(abs(x - y) for x, y in zip(a, b)) <= MEAN_ATOL_M, (_means(alone), _means(run))
    assert _best(alone) == _best(run)
    # One folder, one log: process 1 wrote nothing and printed none of the command's lines.
    assert not (tmp_path / "run_not_written").exists()
    assert "mjx-fable" not in log1.read_text() and "adapt_in_evo  gen   2" in log0.read_text()


@pytest.mark.parametrize("argv, message", [
    (["--coordinator", "127.0.0.1:1234"], "--num-processes, --process-id: needed with --coordinator"),
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "--coordinator: expected HOST:PORT"),
    (["--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"], "--process-id: must lie in [0, 2)"),
    (["--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"], "--num-processes: must be >= 1"),
])
def test_bad_cluster_options_are_one_line(argv, message, capsys):
    assert cli.main(["evolve", *argv, *TINY]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_a_malformed_heartbeat_is_one_line(monkeypatch, capsys):
    monkeypatch.setenv(cluster.HEARTBEAT_ENV, "soon")
    assert cli.main(["evolve", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "0", *TINY]) == 2
    assert f"{cluster.HEARTBEAT_ENV}: expected whole seconds >= 2, got 'soon'" in capsys.readouterr().err


def test_shares_cover_every_rollout_once():
    for n in (1, 5, 10, 11):
        for procs in (1, 2, 3, 4):
            parts = [cluster.Cluster(procs, i).part(n) for i in range(procs)]
            covered = [k for lo, hi in parts for k in range(lo, hi)]
            assert covered == list(range(n)), (n, procs, parts)
            assert all(hi - lo <= cluster.Cluster(procs, 0).chunk(n) for lo, hi in parts)


# `reproduce` over two processes: process 0 runs the stages, process 1 serves their rollouts (cluster.lead /
# serve). The tiny study of tests/study/test_reproduce.py up to the selection (the evolution, then the tests'
# path: experiments.run_test), videos off.
STUDY = ["--scale", "quick", "evolve.generations=2", "evolve.population=4", "rollout.duration=0.5", "cerebellum.max_rfs=8",
         "study.select_top=2", "study.select_repeats=2", "study.max_batch=4", "study.trace_every=5", "study.video_runs=0",
         "--until", "select"]
# A selection score is a mean of float32 distances whose batch differs between one process and two (each
# process its share): they agree to ~1e-8 m here (measured); a split that mixed up rollouts moves them by mm.
SCORE_ATOL_M = 1e-6


def _winners(folder):
    return json.loads((folder / "select" / "winners.json").read_text())


def test_reproduce_over_two_processes_is_one_process_s_study_and_survives_a_kill(tmp_path, capsys):
    one = tmp_path / "one"
    assert cli.main(["reproduce", "--out", str(one), *STUDY]) == 0
    capsys.readouterr()
    # Process 1 killed at its first exchange after the evolution (2 generations x 2 arms): the selection's rollouts.
    p0, p1, (log0, _) = _pair(tmp_path, "run", env1={"MJX_FABLE_FAULT": "cluster:gather@5"}, command=("reproduce",),
                              args=STUDY)
    assert p1.wait(WAIT_S) == -9
    assert p0.wait(60) == EXIT_PEER_LOST
    errors = [line for line in log0.read_text().splitlines() if "error:" in line]
    assert len(errors) == 1 and "rollouts' results" in errors[0], errors
    assert "rerun the same command with 2 processes" in errors[0], errors
    run = tmp_path / "run"
    stages = json.loads((run / "stages.json").read_text())
    assert stages["evolve"]["done"] and "select" not in stages
    # The same command continues it over two: the study one process makes.
    q0, q1, (log0, log1) = _pair(tmp_path, "run", command=("reproduce",), args=STUDY)
    assert q0.wait(WAIT_S) == 0 and q1.wait(WAIT_S) == 0, log0.read_text()[-2000:] + log1.read_text()[-2000:]
    assert _best(one / "evolution") == _best(run / "evolution")
    a, b = _winners(one)["winners"], _winners(run)["winners"]
    assert [(w["arm"], w["run"], w["candidate"]) for w in a] == [(w["arm"], w["run"], w["candidate"]) for w in b]
    assert {w["arm"] for w in a} == set(ARMS)
    for wa, wb in zip(a, b):
        assert abs(wa["distance_with_cerebellum_m"] - wb["distance_with_cerebellum_m"]) <= SCORE_ATOL_M, (wa, wb)
    stages = json.loads((run / "stages.json").read_text())
    assert stages["select"]["machine"]["processes"] == 2
    # One folder, one log.
    assert not (tmp_path / "run_not_written").exists()
    assert "mjx-fable" not in log1.read_text() and "select: done" in log0.read_text()


GENOME = Path(__file__).resolve().parents[1] / "benchmarks" / "evolve_default_cpu"
EVALUATE = [str(GENOME), "rollout.duration=0.3", "--damping", "0.1,0.2", "--noise", "0.05", "--friction", "0.5,1",
            "--repeats", "2", "--x64"]
# float64: the two layouts (4 rollouts in one batch, or 2 + 2) agree to the last bits (1 ulp seen).
EVAL_ATOL_M = 1e-10


def test_evaluate_over_two_processes_is_one_process_s(tmp_path):
    assert cli.main(["evaluate", *EVALUATE, "--json", str(tmp_path / "one.json")]) == 0
    p0, p1, (log0, log1) = _pair(tmp_path, "two", command=("evaluate",), args=[*EVALUATE, "--json", str(tmp_path / "two.json")])
    assert p0.wait(WAIT_S) == 0 and p1.wait(WAIT_S) == 0, log0.read_text()[-2000:] + log1.read_text()[-2000:]
    one, two = (json.loads((tmp_path / f).read_text())["rows"] for f in ("one.json", "two.json"))
    assert len(one) == len(two) == 4
    for ra, rb in zip(one, two):
        assert max(abs(x - y) for x, y in zip(ra["distance"], rb["distance"])) <= EVAL_ATOL_M, (ra, rb)
    assert "mjx-fable" not in log1.read_text() and "wrote" in log0.read_text()
