"""Faults and bad files: every file the tool reads back fails with one line naming it when it is bad
(and nothing is overwritten), a kill at any write of a generation resumes to exactly the uninterrupted
result, a full disk or an unwritable folder fails clearly and keeps the last good checkpoint, a NaN
rollout is counted and never stops a batch, and two identical runs are bit-identical.
docs/reliability.md is the table of these tests.

The bookkeeping tests use the bowl stub (tests/_stubs.py): the real strategy, logs and files with the
physics replaced by a cheap function, so each run compiles in seconds; the real-physics tests are the
determinism and NaN ones here and the resume tests of test_evolve.py."""

import errno
import io
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _stubs import use_bowl
from mjx_fable import cli, config, evolve, experiments, files, robot
from mjx_fable import study_config
from mjx_fable.study import reproduce

HERE = Path(__file__).resolve().parent
STUB = ["name=stub", "rollout.duration=0.2", "evolve.generations=3", "evolve.population=4"]


class Killed(BaseException):
    """SIGKILL, in-process: nothing after the fault point runs (no handler catches a BaseException)."""


@pytest.fixture
def kill_at(monkeypatch):
    """kill_at("point@n"): the n-th time execution reaches files' fault point, raise Killed."""

    def kill():
        raise Killed

    def arm(spec):
        files._fault_counts.clear()
        monkeypatch.setenv(files.FAULT_ENV, spec)

    monkeypatch.setattr(files, "_kill", kill)
    yield arm
    files._fault_counts.clear()


def content(folder: Path) -> dict:
    """A run folder's files as comparable values: log rows without their wall times (the one thing that
    differs between identical runs), npz files as their arrays, everything else as bytes."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        rel = str(p.relative_to(folder))
        if p.suffix == ".jsonl":
            rows = [json.loads(line) for line in p.read_text().splitlines()]
            for r in rows:
                r.pop("wall_s", None)
            out[rel] = rows
        elif p.suffix == ".npz":
            out[rel] = {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in files.load_npz(p, "npz")[0].items()}
        else:
            out[rel] = p.read_bytes()
    return out


def one_error(capsys) -> str:
    """The CLI's error: exactly one line, the last thing printed (no traceback after it)."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1 and err.rstrip().endswith(lines[0]), err
    return lines[0]


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted stub run every interrupted one must equal."""
    out = tmp_path_factory.mktemp("faults") / "reference"
    with pytest.MonkeyPatch.context() as mp:
        use_bowl(mp)
        evolve.run(config.load(None, STUB), out)
    return out


# ---------------------------------------------------------------------------------------------
# Interruptions


KILL_POINTS = [
    "generations:partial", "generations:appended", "individuals:partial", "individuals:appended",
    "best_genome:partial", "best_genome:written", "best_genome:replaced",
    "checkpoint:partial", "checkpoint:written", "checkpoint:previous", "checkpoint:replaced",
]


@pytest.mark.parametrize("point", KILL_POINTS)
def test_a_kill_at_any_write_resumes_to_the_uninterrupted_result(point, reference, tmp_path, monkeypatch, kill_at, capsys):
    use_bowl(monkeypatch)
    cfg = config.load(None, STUB)
    out = tmp_path / "run"
    kill_at(f"{point}@2")  # in the second generation that reaches it
    with pytest.raises(Killed):
        evolve.run(cfg, out)
    # What the kill left is whole: the best genome the last completed write put there, never part of one
    # (generation 0's when killed in generation 1's write of it or before it; `checkpoint:previous` is
    # reached only from generation 2 on, the first checkpoint having no predecessor).
    doc = files.read_json(out / "best_genome.json", "genome file", keys=("generations_done", "runs"))
    assert doc["generations_done"] - 1 == {"best_genome:replaced": 1, "checkpoint:previous": 2}.get(
        point, 1 if point.startswith("checkpoint:") else 0)
    monkeypatch.delenv(files.FAULT_ENV)
    evolve.run(cfg, out, resume=True)
    assert content(out) == content(reference)  # logs, best genome, checkpoints; no temporary file left
    if point == "checkpoint:previous":  # the newest was not in place: the previous one was used, and said so
        assert "using the previous one" in capsys.readouterr().err


def _write_doc(fmt: str, path: Path, version: int) -> None:
    """Version `version` of a document of format `fmt`, through the writer the tool uses for it."""
    if fmt == "json":
        files.write_json(path, {"generation": version, "runs": [{"run": 0, "distance_m": float(version)}]})
    elif fmt == "yaml":
        files.atomic_write(path, config.dump(config.load(None, [f"evolve.seed={version}", "name=kill"])))
    elif fmt == "csv":
        reproduce.write_table(path, {c: np.full(3, version) for c in reproduce.TABLE_COLUMNS})
    elif fmt == "npz":  # a checkpoint, its predecessor kept as .prev
        files.save_npz(path, {"generations_done": np.asarray(version), "x": np.full(1000, float(version))},
                       keep_previous=True)
    else:  # a JSON-lines log rewritten whole (a log trimmed on resume)
        files.write_lines(path, [{"generation": g, "version": version} for g in range(version + 1)])


@pytest.mark.parametrize("stage", ["partial", "written"])
@pytest.mark.parametrize("fmt, name", [("json", "best_genome.json"), ("yaml", "config.yaml"), ("csv", "table.csv"),
                                       ("jsonl", "generations.jsonl"), ("npz", "checkpoint.npz")])
def test_a_kill_in_mid_write_leaves_the_previous_complete_file(fmt, name, stage, tmp_path, monkeypatch, kill_at):
    # A kill with half the new bytes written (partial), or with the new file complete but not yet in place
    # (written), must leave the old file exactly as it was: a file written in place would be cut short.
    # (For a checkpoint a resume would fall back to .prev and hide a cut newest one: this sees the file.)
    path = tmp_path / name
    _write_doc(fmt, path, 1)
    before = path.read_bytes()
    kill_at(f"{files.kind_of(path)}:{stage}")
    with pytest.raises(Killed):
        _write_doc(fmt, path, 2)
    assert path.read_bytes() == before
    monkeypatch.delenv(files.FAULT_ENV)
    _write_doc(fmt, path, 3)  # the next write replaces it whole, and leaves no temporary file behind
    kept = [name, files.previous_path(path).name] if fmt == "npz" else [name]
    assert path.read_bytes() != before and sorted(p.name for p in tmp_path.iterdir()) == sorted(kept)


def test_a_real_sigkill_in_mid_checkpoint_resumes_exactly(reference, tmp_path):
    out = tmp_path / "killed"
    run = [sys.executable, str(HERE / "_stubs.py"), "evolve", "--out", str(out)]
    env = {k: v for k, v in os.environ.items() if k != files.FAULT_ENV}
    p = subprocess.run([*run, *STUB], env={**env, files.FAULT_ENV: "checkpoint:partial@2"},
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == -signal.SIGKILL, p.stderr[-3000:]
    assert (out / "checkpoint.npz.tmp").stat().st_size > 0  # half a checkpoint on disk
    assert int(files.load_npz(out / "checkpoint.npz", "checkpoint")[0]["generations_done"]) == 1
    p = subprocess.run([*run, "--resume"], env=env, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert content(out) == content(reference)


def _inside_largest_member(npz) -> int:
    """The offset of the middle byte of the largest array stored in an .npz (a zip)."""
    import struct
    import zipfile

    with zipfile.ZipFile(npz) as z:
        info = max(z.infolist(), key=lambda i: i.compress_size)
    raw = npz.read_bytes()
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26:info.header_offset + 30])
    return info.header_offset + 30 + name_len + extra_len + info.compress_size // 2


def test_a_damaged_newest_checkpoint_falls_back_to_the_previous_one(reference, tmp_path, monkeypatch, kill_at, capsys):
    use_bowl(monkeypatch)
    cfg = config.load(None, STUB)
    out = tmp_path / "run"
    kill_at("checkpoint:replaced@2")  # two generations done and checkpointed, then killed
    with pytest.raises(Killed):
        evolve.run(cfg, out)
    monkeypatch.delenv(files.FAULT_ENV)
    ck = out / "checkpoint.npz"
    data = bytearray(ck.read_bytes())
    data[_inside_largest_member(ck)] ^= 0xFF  # one flipped byte on disk, in an array's bytes (not the zip's headers)
    ck.write_bytes(bytes(data))
    evolve.run(cfg, out, resume=True)
    assert "checkpoint" in (err := capsys.readouterr().err) and "using the previous one" in err
    assert content(out) == content(reference)


# ---------------------------------------------------------------------------------------------
# Disk and permissions


@pytest.mark.parametrize("target", ["checkpoint.npz.tmp", "generations.jsonl", "best_genome.json.tmp"])
def test_a_full_disk_fails_clearly_keeps_the_last_checkpoint_and_resumes(target, reference, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    real_open = open
    writes = []

    def full_open(path, mode="r", *args, **kwargs):
        if Path(path).name == target and ("w" in mode or "a" in mode):
            writes.append(path)
            if len(writes) == 2:  # the second generation's write: a few bytes get out, then the disk is full
                with real_open(path, mode, *args, **kwargs) as f:
                    f.write(b"{\"gen" if "b" in mode else "{\"gen")
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_open(path, mode, *args, **kwargs)

    monkeypatch.setattr(files, "_open", full_open)
    out = tmp_path / "full"
    assert cli.main(["evolve", "--out", str(out), *STUB]) == 2
    err = capsys.readouterr().err
    assert "disk is full" in err and "--resume" in err and target.split(".")[0] in err
    assert int(files.load_npz(out / "checkpoint.npz", "checkpoint")[0]["generations_done"]) == 1
    assert not list(out.glob("*.tmp"))  # the failed write cleaned up after itself
    monkeypatch.setattr(files, "_open", real_open)  # space freed
    assert cli.main(["evolve", "--out", str(out), "--resume"]) == 0
    assert content(out) == content(reference)


def test_an_unwritable_output_folder_fails_before_compiling(tmp_path, monkeypatch, capsys):
    def no_compile(*a, **k):
        raise AssertionError("compiled although the output folder cannot be written")

    monkeypatch.setattr(evolve, "generation_fn", no_compile)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert cli.main(["evolve", "--out", str(blocker / "run"), *STUB]) == 2
    assert f"output folder {blocker / 'run'} cannot be created" in capsys.readouterr().err

    # A folder without write permission (root ignores chmod, so the refusal comes at the probe file).
    def refuse(path, mode="r", *a, **k):
        if ".mjx_fable_write_probe" in str(path):
            raise PermissionError(errno.EACCES, "Permission denied")
        return open(path, mode, *a, **k)

    monkeypatch.setattr(files, "_open", refuse)
    for argv in (["evolve", "--out", str(tmp_path / "e"), *STUB],
                 ["reproduce", "--scale", "quick", "--out", str(tmp_path / "r")],
                 ["bench", "--batches", "1", "--out", str(tmp_path / "b" / "bench.json")],
                 ["evaluate", str(HERE.parent / "benchmarks" / "evolve_default_cpu"), "--json", str(tmp_path / "j" / "r.json")]):
        assert cli.main(argv) == 2, argv
        assert "is not writable: Permission denied" in capsys.readouterr().err, argv


# ---------------------------------------------------------------------------------------------
# Bad files: one line naming the file, exit 2, nothing overwritten


def _npz(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _stamped(path: Path, version: int) -> bytes:
    """The checkpoint claiming another format version, with a valid checksum (consistent, but newer)."""
    payload = {**files.load_npz(path, "checkpoint")[0], files._NPZ_VERSION: np.asarray(version)}
    payload[files._CHECKSUM] = np.asarray(files._digest(payload))
    return _npz(payload)


def _other_config_checkpoint(tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("other") / "run"
    with pytest.MonkeyPatch.context() as mp:
        use_bowl(mp)
        evolve.run(config.load(None, [*STUB, "evolve.evolve_pid=false", "evolve.generations=1"]), out)  # 14-D
    return (out / "checkpoint.npz").read_bytes()


def _damage_checkpoint(kind, ck: Path, tmp_path_factory) -> bytes:
    good = ck.read_bytes()
    return {
        "empty": lambda: b"",
        "truncated": lambda: good[: len(good) // 2],
        "garbage": lambda: np.random.default_rng(0).bytes(4096),
        "pickle": lambda: pickle.dumps({"strategy": [1, 2, 3]}),
        "object array": lambda: _npz({"generations_done": np.asarray([{"a": 1}], dtype=object)}),
        "newer format": lambda: _stamped(ck, 99),
        "flipped array": lambda: _flip_array(ck),
        "another kind": lambda: _npz({"names": np.asarray(["x"])}),
        "another config": lambda: _other_config_checkpoint(tmp_path_factory),
    }[kind]()


def _flip_array(ck: Path) -> bytes:
    """An array changed but the stored checksum kept (a consistent zip whose content is not what was written)."""
    with np.load(ck) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["generations_done"] = np.asarray(2)
    return _npz(arrays)


@pytest.mark.parametrize("kind, message", [
    ("empty", "is empty"), ("truncated", "not an npz archive|truncated or damaged"), ("garbage", "not an npz archive"),
    ("pickle", "not an npz archive"), ("object array", "pickled (object) data"), ("newer format", "newer mjx_fable"),
    ("flipped array", "checksum mismatch"), ("another kind", "not written by mjx-fable evolve"), ("another config", "belongs to another run (config"),
])
def test_a_bad_checkpoint_is_named_and_nothing_is_overwritten(kind, message, reference, tmp_path, tmp_path_factory,
                                                               monkeypatch, capsys):
    use_bowl(monkeypatch)
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    (out / "checkpoint.prev.npz").unlink()  # no previous checkpoint to fall back to
    (out / "checkpoint.npz").write_bytes(_damage_checkpoint(kind, out / "checkpoint.npz", tmp_path_factory))
    before = snapshot(out)
    assert cli.main(["evolve", "--out", str(out), "--resume"]) == 2
    err = one_error(capsys)
    assert str(out / "checkpoint.npz") in err, err
    assert any(m in err for m in message.split("|")), err
    assert snapshot(out) == before


def _json_damage(kind: str, good: bytes) -> bytes:
    return {
        "empty": b"",
        "truncated": good[: len(good) // 2],
        "garbage": np.random.default_rng(1).bytes(512),
        "a list": b"[1, 2, 3]\n",
        "newer format": json.dumps({**json.loads(good), "format_version": 99}).encode(),
        "no params": json.dumps({**json.loads(good), "runs": [{"run": 0}]}).encode(),
        "a missing gene": json.dumps({**json.loads(good), "runs": [{**json.loads(good)["runs"][0], "params": {"mu": 1.0}}]}).encode(),
    }[kind]


@pytest.mark.parametrize("kind, message", [
    ("empty", "is empty"), ("truncated", "not JSON at line"), ("garbage", "binary|not UTF-8"),
    ("a list", "expected a JSON object"), ("newer format", "newer mjx_fable"), ("no params", "holds no runs with params"),
    ("a missing gene", "genome file"),
])
def test_a_bad_best_genome_is_named(kind, message, reference, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    path = out / "best_genome.json"
    path.write_bytes(_json_damage(kind, path.read_bytes()))
    before = snapshot(out)
    assert cli.main(["evaluate", str(out), "--json", str(tmp_path / "res.json")]) == 2
    err = one_error(capsys)
    assert str(path) in err and any(m in err for m in message.split("|")), err
    assert snapshot(out) == before and not (tmp_path / "res.json").exists()


@pytest.mark.parametrize("file, damage, message", [
    ("config.yaml", b"", "is empty"),
    ("config.yaml", b"\x00\x01\x02binary", "is binary"),
    ("config.yaml", b"# only a comment\n", "holds no settings"),
    ("config.yaml", b"- a\n- list\n", "expected a mapping"),
    ("config.yaml", b"evolve: {generations: [\n", "not valid YAML at line"),
    ("config.yaml", b"format_version: 99\nname: stub\n", "newer mjx_fable"),
    ("generations.jsonl", "middle", "line 2 is not a JSON object"),
    ("generations.jsonl", "drop first", "holds generations [1, 2]"),
    ("generations.jsonl", "newer", "newer mjx_fable"),
    ("individuals.jsonl", "middle", "line 2 is not a JSON object"),
])
def test_a_bad_log_or_config_in_a_run_folder_is_named(file, damage, message, reference, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    out = tmp_path / "run"
    shutil.copytree(reference, out)
    path = out / file
    if isinstance(damage, bytes):
        path.write_bytes(damage)
    else:
        lines = path.read_text().splitlines()
        if damage == "middle":
            lines[1] = lines[1][: len(lines[1]) // 2]
        elif damage == "drop first":
            lines = lines[1:]
        else:
            lines[0] = json.dumps({**json.loads(lines[0]), "format_version": 99})
        path.write_text("".join(ln + "\n" for ln in lines))
    before = snapshot(out)
    assert cli.main(["evolve", "--out", str(out), "--resume"]) == 2
    err = one_error(capsys)
    assert str(path) in err and message in err, err
    assert snapshot(out) == before


def test_folders_that_are_not_runs_are_named(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["evaluate", str(empty)]) == 2
    assert f"genome file not found: {empty / 'best_genome.json'}" in capsys.readouterr().err
    assert cli.main(["evolve", "--out", str(empty), "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    sweep = tmp_path / "sweep"
    (sweep / "arm_a").mkdir(parents=True)
    (sweep / "sweep.yaml").write_text("name: s\n")
    (sweep / "arm_a" / "best_genome.json").write_text("{}")
    assert cli.main(["evaluate", str(sweep)]) == 2
    assert f"is a sweep folder; its arms: {sweep / 'arm_a'}" in capsys.readouterr().err
    (empty / "config.yaml").write_text(config.dump(config.load(None, STUB)))
    assert cli.main(["evolve", "--out", str(empty), "--resume"]) == 2
    assert f"no checkpoint in {empty}" in capsys.readouterr().err


def _study_folder(tmp_path: Path) -> Path:
    """A reproduce folder whose stages up to `grid` are recorded as done, with stand-in results."""
    out = tmp_path / "study"
    study = study_config.load_study(scale="quick")
    out.mkdir()
    (out / reproduce.STUDY_FILE).write_text(study_config.dump_study(study))
    done = {"done": True, "wall_s": 1.0, "finished": "2026-12-16 00:00:00", "machine": {}, "summary": {}}
    files.write_json(out / reproduce.STAGES_FILE, {"machine": {}, **{s: done for s in ("evolve", "select", "budget", "base", "dynamic", "grid")}})
    files.write_json(out / "select" / "winners.json", {"winners": [], "candidates": []})
    reproduce.write_table(out / "grid" / "table.csv", {c: np.zeros(2) for c in reproduce.TABLE_COLUMNS})
    return out


@pytest.mark.parametrize("file, damage, message", [
    ("stages.json", b"{\"evolve\": {\"done\": tr", "not JSON at line 1"),
    ("stages.json", b"{\"format_version\": 99}", "newer mjx_fable"),
    ("stages.json", b"{\"nonsense\": {}}", "unexpected entry 'nonsense'"),
    ("grid/table.csv", b"", "is empty"),
    ("grid/table.csv", b"a,b\n1,2\n", "lacks the column(s) controller"),
    ("grid/table.csv", b"\x89PNG\r\n\x1a\n\x00\x00", "is binary"),
])
def test_bad_study_files_are_named(file, damage, message, tmp_path, capsys):
    out = _study_folder(tmp_path)
    (out / file).write_bytes(damage)
    before = snapshot(out)
    assert cli.main(["reproduce", "--out", str(out)]) == 2
    err = one_error(capsys)
    assert str(out / file) in err and message in err, err
    assert snapshot(out) == before


def test_bad_traces_and_selection_files_are_named(tmp_path):
    out = _study_folder(tmp_path)
    (out / "base").mkdir()
    (out / "base" / "traces.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(files.FileError, match="traces .*traces.npz: truncated or damaged"):
        reproduce.load_traces(out / "base" / "traces.npz")
    (out / "select" / "winners.json").write_text('{"winners": [')
    ctx = reproduce.Context(study=study_config.load_study(scale="quick"), out=out, x64=False, log=print)
    with pytest.raises(files.FileError, match="selection .*winners.json: not JSON"):
        reproduce.winners(ctx)


# ---------------------------------------------------------------------------------------------
# Versions


def test_every_file_a_run_writes_carries_the_format_version(reference):
    assert (reference / "config.yaml").read_text().startswith(f"{files.VERSION_KEY}: {files.FORMAT_VERSION}\n")
    config.load(reference / "config.yaml")
    for log in ("generations.jsonl", "individuals.jsonl"):
        rows = [json.loads(x) for x in (reference / log).read_text().splitlines()]
        assert rows and all(r[files.VERSION_KEY] == files.FORMAT_VERSION for r in rows), log
    assert json.loads((reference / "best_genome.json").read_text())[files.VERSION_KEY] == files.FORMAT_VERSION
    with np.load(reference / "checkpoint.npz") as z:
        assert int(z[files._NPZ_VERSION]) == files.FORMAT_VERSION and files._CHECKSUM in z.files


# ---------------------------------------------------------------------------------------------
# Numerical faults and determinism (real physics)


def test_a_nan_robot_in_a_grid_is_counted_ranked_worst_and_leaves_the_batch_unchanged(monkeypatch):
    from test_experiments import _controllers

    args = dict(noise=[0.0, 0.05], schedules=[((0.0, 1.0),), ((0.0, 0.3),)], ground_labels=[1.0, 0.3], repeats=2,
                duration=0.2, window=(0.1, 0.2), seed=5, trace_every=5, x64=True)
    ctrls = _controllers()
    clean = experiments.run_test(ctrls, damping=[0.15, 0.22], **args).table
    real = robot.make_variant

    def poisoned(hip_damping=robot.NOMINAL_DAMPING, *a, **k):  # robot 1's damping becomes NaN inside the batch
        v = real(hip_damping, *a, **k)
        return v._replace(hip_damping=v.hip_damping * np.nan) if hip_damping == 0.22 else v

    monkeypatch.setattr(robot, "make_variant", poisoned)
    bad = experiments.run_test(ctrls, damping=[0.15, 0.22], **args).table
    hit = bad["robot"] == 1
    assert len(bad["distance"]) == len(clean["distance"]) == 16  # nothing stopped
    assert bad["invalid"][hit].all() and not bad["invalid"][~hit].any()  # counted in its cells
    assert (bad["distance"][hit] == 0).all() and (bad["distance"][~hit] > 0).all()  # ranked below every walk
    for k, col in clean.items():  # every other rollout of the batch bit for bit as without the fault
        np.testing.assert_array_equal(bad[k][~hit], col[~hit], err_msg=k)


def test_the_same_config_and_seed_give_bit_identical_runs(tmp_path):
    tiny = ["name=tiny", "rollout.duration=0.2", "evolve.generations=2", "evolve.population=4"]  # test_evolve's
    for name in ("a", "b"):
        assert cli.main(["evolve", "--out", str(tmp_path / name), *tiny]) == 0
    assert content(tmp_path / "a") == content(tmp_path / "b")


def test_a_selection_candidate_with_an_invalid_rollout_ranks_below_every_valid_one(monkeypatch):
    # Candidate 0 has the higher mean distance but one invalid (NaN or exploded) rollout, whose distance
    # counts as 0: a plain mean would still choose it; the rule must choose candidate 1.
    cfg = config.load()
    x = np.zeros(17, np.float32)
    cands = [experiments.Controller("after", "adapt_after_evo", 0, cfg, x) for _ in range(2)]

    def fake_run_test(labelled, *args, **kwargs):
        table = {"controller": np.asarray([c.label for c in labelled for _ in range(2)]),
                 "distance": np.asarray([3.0, 0.0, 1.0, 1.0]), "invalid": np.asarray([False, True, False, False]),
                 "fallen": np.zeros(4, bool)}
        return experiments.TestRun(table, None, ["native"])

    monkeypatch.setattr(experiments, "run_test", fake_run_test)
    _, best = experiments.select_after_evo(cands, study_config.StudyConfig())
    assert best == {0: 1}


def test_a_selection_candidate_that_falls_ranks_below_one_that_stays_upright(monkeypatch):
    # Three candidates: 0 walks farthest but flips in one repetition, 1 flips in both, 2 walks least and
    # never flips; 2 must be chosen. Among candidates that all fall, the farther one wins (0 over 1).
    cfg = config.load()
    x = np.zeros(17, np.float32)

    def fake(distance, fallen):
        def run(labelled, *args, **kwargs):
            return experiments.TestRun({"controller": np.asarray([c.label for c in labelled for _ in range(2)]),
                                        "distance": np.asarray(distance), "invalid": np.zeros(len(distance), bool),
                                        "fallen": np.asarray(fallen)}, None, ["native"])
        return run

    cands = [experiments.Controller("after", "adapt_after_evo", 0, cfg, x) for _ in range(3)]
    monkeypatch.setattr(experiments, "run_test", fake([3.0, 2.0, 2.5, 2.5, 0.5, 0.4], [False, True, True, True, False, False]))
    assert experiments.select_after_evo(cands, study_config.StudyConfig())[1] == {0: 2}
    monkeypatch.setattr(experiments, "run_test", fake([3.0, 2.0, 2.5, 2.5, 0.5, 0.4], [False, True, True, True, True, False]))
    assert experiments.select_after_evo(cands, study_config.StudyConfig())[1] == {0: 0}


def test_the_repeats_selection_ranks_either_arm_fall_aware_over_its_draws(monkeypatch):
    # study.selection = repeats re-evaluates an adapt-in-evo arm's candidates the same way: over
    # select_repeats draws each (with at least select_noise of noise), and a candidate whose robot flipped
    # in any draw ranks below every one that never did, whatever its distance; among equal falls the farther.
    cfg = config.load_sweep(Path(__file__).resolve().parents[1] / "configs" / "paper_both.yaml").arm("adapt_in_evo")
    x = np.zeros(14, np.float32)
    st = study_config.StudyConfig(select_repeats=3)
    seen = {}

    def fake(distance, fallen):
        def run(labelled, damping, noise, schedules, grounds, repeats, *args, **kwargs):
            seen.update(noise=list(noise), repeats=repeats, controller=kwargs.get("controller"))
            return experiments.TestRun({"controller": np.asarray([c.label for c in labelled for _ in range(repeats)]),
                                        "distance": np.asarray(distance), "invalid": np.zeros(len(distance), bool),
                                        "fallen": np.asarray(fallen)}, None, ["native"])
        return run

    cands = [experiments.Controller("in", "adapt_in_evo", 0, cfg, x) for _ in range(3)]
    monkeypatch.setattr(experiments, "run_test", fake([3.0, 3.0, 3.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.4],
                                                      [False, False, True, False, True, True, False, False, False]))
    table = experiments.reevaluate(cands, st, st.select_repeats, st.select_noise).table
    assert seen == {"noise": [0.02], "repeats": 3, "controller": "pid+cerebellum"}  # the noise-free robot gets 2 %
    scores = experiments.candidate_scores(table, 3, cfg.evolve.fitness_fall)
    assert [s["fallen"] for s in scores] == [1, 2, 0]
    assert experiments.choose_winners(cands, scores) == {0: 2}  # the one that never falls
    monkeypatch.setattr(experiments, "run_test", fake([3.0, 3.0, 3.0, 2.0, 2.0, 2.0, 0.5, 0.5, 0.4],
                                                      [False, False, True, False, False, True, False, True, False]))
    table = experiments.reevaluate(cands, st, st.select_repeats, st.select_noise).table
    assert experiments.choose_winners(cands, experiments.candidate_scores(table, 3)) == {0: 0}  # equal falls: farthest
