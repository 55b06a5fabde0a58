"""Issue 26, the second round of hardening: nothing lost on a full disk or over a foreign file, no
traceback, no silent wrong result, and what a new user trips on. Each test fails on main before the
issue (docs/reliability.md lists them beside the faults they guard against); `scripts/attacks.py` reruns
the attacks themselves as a user would.

The evolutions are the bowl stub's (tests/_stubs.py): every refusal here comes before anything compiles,
and the runs that do compile take seconds. The studies compared are the committed paper-scale ones."""

import errno
import importlib.util
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from _stubs import use_bowl
from mjx_fable import cli, config, evolve, files, memory, render
from mjx_fable import study_config
from mjx_fable.cli import commands
from mjx_fable import problem as problem_lib
from mjx_fable.study import reproduce

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
CONFIGS = ROOT / "configs"
GENOME = ROOT / "benchmarks" / "evolve_default_cpu"
S1, S5 = ROOT / "benchmarks" / "reproduce_paper_cpu_native_fidelity", ROOT / "benchmarks" / "reproduce_paper_cpu_native_s5"
STUB = ["name=stub", "rollout.duration=0.2", "evolve.generations=3", "evolve.population=4"]
SWEEP = """name: two
evolve: {generations: 2, population: 4}
rollout: {duration: 0.2}
arms:
  a: {evolve: {seed: 0}}
  b: {evolve: {seed: 1}}
"""


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error(capsys) -> str:
    """The CLI's error: exactly one line, the last thing printed (no traceback after it)."""
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1 and err.rstrip().endswith(lines[0]), err
    assert "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A finished 3-generation stub run."""
    out = tmp_path_factory.mktemp("hardening2") / "run"
    with pytest.MonkeyPatch.context() as mp:
        use_bowl(mp)
        evolve.run(config.load(None, STUB), out)
    return out


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _copy_study(src: Path, dst: Path) -> Path:
    """What compare reads of a study: study.yaml and the three test tables."""
    for rel in ("study.yaml", "base/table.csv", "grid/table.csv", "dynamic/table.csv"):
        (dst / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / rel, dst / rel)
    return dst


# ---------------------------------------------------------------------------------------------
# Data lost


def test_compare_never_replaces_a_comparison_without_force(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli.main(["compare", f"{S1}=A", f"{S5}=B", "--out", str(out)]) == 0
    capsys.readouterr()
    before = snapshot(out)
    assert cli.main(["compare", f"{S5}=C", f"{S1}=D", "--out", str(out)]) == 2
    assert f"{out} holds a comparison (compare.md); it is never replaced unless you pass --force" in one_error(capsys)
    assert snapshot(out) == before
    assert cli.main(["compare", f"{S5}=C", f"{S1}=D", "--out", str(out), "--force"]) == 0
    assert "| C: adapt_after_evo |" in (out / "compare.md").read_text()


def _failing_encoder(monkeypatch, how: str):
    """Encoders that fail as on a full disk: ffmpeg leaves a cut file and exits without a word (what
    imageio-ffmpeg reports), Pillow raises ENOSPC."""
    real = render._encode

    def encode(tmp, video, fps):
        if how == "silent":
            real(tmp, video, fps)
            data = tmp.read_bytes()
            tmp.write_bytes(data[: len(data) // 3])  # the muxer stopped: no index at the end
        else:
            tmp.write_bytes(b"GIF89a")
            raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(render, "_encode", encode)


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
@pytest.mark.parametrize("suffix, how", [(".mp4", "silent"), (".gif", "raises")])
def test_a_failed_video_encoder_keeps_the_old_video_and_fails(suffix, how, tmp_path, monkeypatch):
    video = (np.random.default_rng(0).random((6, 32, 48, 3)) * 255).astype(np.uint8)
    path = tmp_path / f"v{suffix}"
    render.write_video(path, video, 25.0)
    before = path.read_bytes()
    _failing_encoder(monkeypatch, how)
    with pytest.raises(files.FileError, match=f"cannot write {path}: .*the previous version, if any, is unchanged"):
        render.write_video(path, video, 25.0)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == [path.name]


def _short_trace(n: int = 8) -> dict:
    """A replayable trace of n records: the robot's standing pose sliding along x."""
    from mjx_fable import robot

    qpos = np.tile(robot.load_model().key_qpos[0], (n, 1))
    qpos[:, 0] = np.linspace(0.0, 0.2, n)
    return {"qpos": qpos, "t": 0.2 * np.arange(1, n + 1), "xy": qpos[:, :2], "friction": np.ones(n)}


@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")
def test_render_onto_a_full_disk_fails_the_command_and_the_videos_stage(tmp_path, monkeypatch, capsys):
    study = tmp_path / "study"
    for stage in ("base", "dynamic"):
        reproduce.save_traces(study / stage / "traces.npz", {arm: _short_trace() for arm in study_config.STUDY_ARMS})
    out = tmp_path / "old.mp4"
    out.write_bytes(b"a good video")
    _failing_encoder(monkeypatch, "silent")
    assert cli.main(["render", str(study / "base" / "traces.npz"), "--trace", "adapt_in_evo", "--size", "64x48",
                     "--out", str(out)]) == 2
    assert f"cannot write {out}: the video encoder failed" in one_error(capsys)
    assert out.read_bytes() == b"a good video"
    # In a study the videos stage fails (it is not "skipped", and so never recorded as done).
    ctx = reproduce.Context(study=study_config.load_study(scale="quick", overrides=["study.trace_every=10"]), out=study,
                            x64=False, log=lambda line: None)
    monkeypatch.setattr(reproduce, "VIDEO_SIZE", (64, 48))
    with pytest.raises(files.FileError, match="the video encoder failed"):
        reproduce.stage_videos(ctx)
    assert not (study / "videos").exists() or not list((study / "videos").iterdir())


def test_a_newer_checkpoint_is_refused_and_never_overwritten_even_with_a_previous_one(run_folder, tmp_path, monkeypatch,
                                                                                    capsys):
    use_bowl(monkeypatch)
    out = _copy(run_folder, tmp_path / "run")
    ck = out / "checkpoint.npz"
    arrays = {**files.load_npz(ck, "checkpoint")[0], files._NPZ_VERSION: np.asarray(99)}
    arrays[files._CHECKSUM] = np.asarray(files._digest(arrays))
    with open(ck, "wb") as f:
        np.savez(f, **arrays)
    before = snapshot(out)
    assert (out / "checkpoint.prev.npz").is_file()  # a fallback exists, and must not be taken
    assert cli.main(["evolve", "--out", str(out), "--resume", "evolve.generations=4"]) == 2
    err = one_error(capsys)
    assert "written in format 99 by a newer mjx_fable" in err and "never overwritten" in err, err
    assert snapshot(out) == before


# ---------------------------------------------------------------------------------------------
# Tracebacks become one line


def test_deep_nesting_in_yaml_an_override_or_a_genome_is_one_line(run_folder, tmp_path, capsys):
    deep = tmp_path / "deep.yaml"
    deep.write_text("evolve: " + "[" * 5000 + "]" * 5000 + "\n")
    genome = tmp_path / "g" / "best_genome.json"
    genome.parent.mkdir()
    genome.write_text('{"runs": ' + "[" * 100_000 + "]" * 100_000 + "}")
    for argv, message in (
        (["evolve", "--config", str(deep), "--out", str(tmp_path / "x")], "nested more than 32 levels deep"),
        (["evolve", "evolve.population=" + "[" * 5000 + "]" * 5000, "--out", str(tmp_path / "x")],
         "override evolve.population: cannot parse value"),
        (["evaluate", str(genome)], "nested too deeply"),
    ):
        assert cli.main(argv) == 2, argv[:2]
        assert message in one_error(capsys)
    assert not (tmp_path / "x").exists()


def test_ctrl_c_is_one_line_saying_how_to_continue(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    for command, says in (("evolve", "--resume continues from the last checkpoint"), ("reproduce", "continues"),
                          ("render", "nothing was written")):
        monkeypatch.setitem(commands.COMMANDS, command, interrupted)
        argv = [command, "X"] if command == "render" else [command]
        assert cli.main(argv) == 130
        err = capsys.readouterr().err
        assert err.startswith(f"mjx-fable {command}: interrupted; ") and says in err and len(err.splitlines()) == 1, err


def test_a_real_sigint_stops_evolve_with_one_line_and_resume_continues(tmp_path):
    """A real Ctrl-C (SIGINT to the process) in the middle of a stub evolution."""
    out = tmp_path / "run"
    # (Python's own SIGINT handler, as in a terminal: a suite started in the background inherits SIGINT
    # ignored, and the child would then run to its end.)
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler);"
            "sys.path.insert(0, sys.argv[1]); from _stubs import use_bowl; use_bowl();"
            "from mjx_fable import cli, runfolder; real = runfolder.save_checkpoint\n"
            "def ck(*a, **k):\n    real(*a, **k); signal.raise_signal(signal.SIGINT)\n"
            "runfolder.save_checkpoint = ck; sys.exit(cli.main(sys.argv[2:]))")
    p = subprocess.run([sys.executable, "-c", code, str(HERE), "evolve", "--out", str(out), *STUB],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 130, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and p.stderr.rstrip().splitlines()[-1].startswith("mjx-fable evolve: interrupted;")
    assert len((out / "generations.jsonl").read_text().splitlines()) == 1  # generation 0 checkpointed, kept


@pytest.fixture
def read_only(monkeypatch):
    """A read-only file system under the folder this returns: creating or removing a file there fails
    with EROFS (the probe's cleanup included), as on a read-only mount (root ignores chmod)."""
    real_open, real_unlink, real_mkdir = files._open, Path.unlink, Path.mkdir
    root: list[Path] = []

    def inside(path) -> bool:
        return bool(root) and Path(path).absolute().is_relative_to(root[0])

    def ro_open(path, mode="r", *a, **k):
        if inside(path) and any(c in mode for c in "wax+"):
            raise OSError(errno.EROFS, "Read-only file system")
        return real_open(path, mode, *a, **k)

    def ro_unlink(self, missing_ok=False):
        if inside(self):
            raise OSError(errno.EROFS, "Read-only file system")
        return real_unlink(self, missing_ok=missing_ok)

    def ro_mkdir(self, *a, **k):
        if inside(self) and not self.exists():
            raise OSError(errno.EROFS, "Read-only file system")
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(files, "_open", ro_open)
    monkeypatch.setattr(Path, "unlink", ro_unlink)
    monkeypatch.setattr(Path, "mkdir", ro_mkdir)

    def make(folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        root.append(folder.absolute())
        return folder

    return make


def test_a_read_only_out_is_one_line_for_every_command(read_only, run_folder, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    ro = read_only(tmp_path / "ro")
    for argv in (
        ["evolve", "--out", str(ro), *STUB],
        ["reproduce", "--scale", "quick", "--out", str(ro)],
        ["render", str(S1 / "base" / "traces.npz"), "--trace", "adapt_in_evo", "--out", str(ro / "v.mp4")],
        ["compare", str(S1), str(S5), "--out", str(ro)],
        ["bench", "--batches", "1", "--out", str(ro / "b.json")],
        ["evaluate", str(run_folder), "--json", str(ro / "e.json")],
    ):
        assert cli.main(argv) == 2, argv
        assert f"output folder {ro} is not writable: Read-only file system" in one_error(capsys), argv


@pytest.mark.parametrize("argv, message", [
    (["render", "RUN", "--seconds", "nan"], "--seconds: must lie in (0, 3600]"),
    (["render", "RUN", "--seconds", "1e9"], "--seconds: must lie in (0, 3600]"),
    (["evolve", "rollout.duration=1e8"], "rollout.duration: must lie in (0, 3600] s"),
    (["evolve", "robot.control_period=100000.0"], "robot.control_period: must be a positive integer multiple of "
                                                  "timestep=0.002, at most 1 s"),
    (["reproduce", "study.grid_duration=1e9"], "study.grid_duration: must lie in (0, 3600] s"),
    (["evaluate", "RUN", "--experiment", "base", "study.base_duration=5000"], "study.base_duration: must lie in (0, 3600]"),
    (["bench", "--native-threads", "-3"], "--native-threads: must be >= 1, got -3"),
    (["bench", "--steps", "100000000"], "--steps: must lie in [1, 180000]"),
    (["bench", "--part", "sweep", "--horizon", "nan"], "--horizon: must lie in (0, 3600]"),
])
def test_every_duration_and_count_has_a_bound_named_before_any_work(argv, message, run_folder, tmp_path, monkeypatch,
                                                                    capsys):
    def no_work(*a, **k):
        raise AssertionError("worked although an option is out of its bounds")

    monkeypatch.setattr(problem_lib, "build_problem", no_work)
    monkeypatch.setattr(render, "genome_trace", no_work)
    argv = [str(run_folder) if a == "RUN" else a for a in argv]
    if argv[0] in ("evolve", "reproduce", "bench"):
        argv += ["--out", str(tmp_path / ("o.json" if argv[0] == "bench" else "o"))]
    assert cli.main(argv) == 2, argv
    assert message in one_error(capsys)
    assert not list(tmp_path.iterdir())


def _with_cell(text: str, row: int, column: str, value: str) -> str:
    """A CSV's text with data row `row` (1-based) holding `value` in `column`."""
    lines = text.splitlines(keepends=True)
    cells = lines[row].rstrip("\n").split(",")
    cells[lines[0].rstrip("\n").split(",").index(column)] = value
    lines[row] = ",".join(cells) + "\n"
    return "".join(lines)


def test_a_cut_or_edited_stage_table_is_named(tmp_path, capsys):
    a, b = _copy_study(S1, tmp_path / "a"), _copy_study(S5, tmp_path / "b")
    grid = a / "grid" / "table.csv"
    text = grid.read_text()
    for damaged, message in (
        (text[: len(text) // 2], "cut off (its last line is incomplete)"),  # a kill in mid-line
        ("".join(text.splitlines(keepends=True)[:-7]), "holds 893 rows, but its test has 900 rollouts"),  # at a line's end
        (_with_cell(text, 5, "distance", "nan"), "row 5 has distance = nan"),
        (_with_cell(text, 6, "robot", ""), "row 6 has robot = nan (empty or not finite"),
    ):
        grid.write_text(damaged)
        assert cli.main(["compare", str(a), str(b), "--out", str(tmp_path / "cmp")]) == 2
        err = one_error(capsys)
        assert f"table {grid}: {message}" in err, err
    assert not (tmp_path / "cmp").exists()


def test_the_stats_stage_names_a_nan_in_the_grid_table(tmp_path):
    out = _copy(S1, tmp_path / "study")
    grid = out / "grid" / "table.csv"
    grid.write_text(_with_cell(grid.read_text(), 3, "distance", "nan"))
    study = study_config.load_study(out / "study.yaml", scale=study_config.study_scale(out / "study.yaml"))
    ctx = reproduce.Context(study=study, out=out, x64=False, log=lambda line: None)
    with pytest.raises(files.FileError, match=r"row 3 has distance = nan"):
        reproduce.stage_stats(ctx)


def test_a_malformed_fault_hook_or_native_variable_is_named(tmp_path, monkeypatch, capsys):
    for var, value, message in (
        ("MJX_FABLE_FAULT", "checkpoint:partial@two", "MJX_FABLE_FAULT: expected point[@n]"),
        ("MJX_FABLE_NATIVE_THREADS", "abc", "MJX_FABLE_NATIVE_THREADS: expected an integer >= 1, got 'abc'"),
        ("MJX_FABLE_NATIVE_THREADS", "0", "MJX_FABLE_NATIVE_THREADS: expected an integer >= 1, got 0"),
        ("MJX_FABLE_NATIVE_MAX_BATCH", "abc", "MJX_FABLE_NATIVE_MAX_BATCH: expected an integer >= 0, got 'abc'"),
    ):
        with monkeypatch.context() as mp:
            mp.setenv(var, value)
            assert cli.main(["evolve", "--out", str(tmp_path / "x"), *STUB]) == 2
            assert message in one_error(capsys)
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------------------------
# Silent wrong results: config


def test_yaml_refuses_duplicate_keys_and_bounds_its_size(tmp_path, capsys):
    dup = tmp_path / "dup.yaml"
    dup.write_text("evolve: {population: 8}\nrollout: {duration: 1.0}\nevolve: {generations: 2}\n")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{n}: &{n} [{', '.join(['*' + p] * 9)}]\n" for p, n in zip("abcdefgh", "bcdefghi")))
    for path, message in ((dup, "line 3 column 1: duplicate key 'evolve' (first at line 1)"),
                          (bomb, "line 1 column 1: expands to 490,329,064 values (through its aliases), more than the "
                                 "100,000 a config may hold")):
        assert cli.main(["evolve", "--config", str(path), "--out", str(tmp_path / "x")]) == 2
        assert f"config file {path}: not valid YAML at {message}" in one_error(capsys)
    with pytest.raises(yaml.YAMLError, match="refers to the node that holds it"):
        config.safe_yaml("&a [1, *a]")
    with pytest.raises(yaml.YAMLError, match="more than the 1,000,000"):
        config.safe_yaml("x" * 1_000_001)
    assert config.safe_yaml("base: &b {population: 4}\nevolve:\n  <<: *b\n  seed: 1\n") == {
        "base": {"population": 4}, "evolve": {"population": 4, "seed": 1}}  # a merge key is no duplicate


def test_a_genome_holds_numbers_not_booleans_or_strings(run_folder, tmp_path, capsys):
    for value in (True, "4.0"):
        folder = _copy(run_folder, tmp_path / f"g{value!r}")
        doc = json.loads((folder / "best_genome.json").read_text())
        doc["runs"][0]["params"]["omega"] = value
        (folder / "best_genome.json").write_text(json.dumps(doc))
        assert cli.main(["evaluate", str(folder)]) == 2
        assert f"genome: omega = {value!r} is not a number" in one_error(capsys)


def test_the_memory_refusal_names_the_key_that_dominates(tmp_path, monkeypatch, capsys):
    assert cli.main(["evolve", "rollout.controller=pid+cerebellum", "evolve.evolve_pid=false", "rollout.duration=0.2",
                     "cerebellum.max_rfs=100000000", "--out", str(tmp_path / "x")]) == 2
    err = one_error(capsys)
    assert "error: cerebellum.max_rfs: one rollout alone needs about" in err and "lower cerebellum.max_rfs" in err, err
    # When a smaller population does fit, the population leads and the rollout's bulk is named beside it.
    parts = {"physics": 1e3, "cerebellum.max_rfs": 9e3, "trace": 0.0}
    monkeypatch.setattr(memory, "available_bytes", lambda on_host=False: 5e4)
    with pytest.raises(config.ConfigError, match=r"^evolve.population: .* lower evolve.population; each rollout's "
                                                 r"10 kB is mostly the cerebellum's receptive-field slots"):
        memory.check("evolve.population", "one generation", 10, 1e4, True, "evolve.population", parts=parts)


def test_an_empty_path_is_refused(capsys):
    for argv in (["evolve", "--out", ""], ["evaluate", ""], ["render", "RUN", "--out", ""], ["compare", "a", "b", "--out", ""]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2 and "an empty path" in capsys.readouterr().err, argv


# ---------------------------------------------------------------------------------------------
# Silent wrong results: resume


def _other_run(tmp_path, overrides) -> Path:
    out = tmp_path / "other"
    evolve.run(config.load(None, [*STUB, *overrides]), out)
    return out


@pytest.mark.parametrize("how", ["another seed's checkpoint", "another config's checkpoint", "population edited",
                                 "duration edited"])
def test_a_checkpoint_of_another_run_or_an_edited_config_is_refused_before_anything_is_written(how, run_folder, tmp_path,
                                                                                               monkeypatch, capsys):
    use_bowl(monkeypatch)
    out = _copy(run_folder, tmp_path / "run")
    if how.endswith("checkpoint"):
        other = _other_run(tmp_path, ["evolve.seed=1"] if "seed" in how else ["rollout.duration=0.4"])
        for name in ("checkpoint.npz", "checkpoint.prev.npz"):
            shutil.copy(other / name, out / name)
    else:
        key, value = ("population: 4", "population: 6") if "population" in how else ("duration: 0.2", "duration: 0.4")
        (out / "config.yaml").write_text((out / "config.yaml").read_text().replace(key, value))
    before = snapshot(out)
    assert cli.main(["evolve", "--out", str(out), "--resume", "evolve.generations=4"]) == 2
    err = one_error(capsys)
    assert f"checkpoint {out / 'checkpoint.npz'}: belongs to another run" in err, err
    assert ("evolve.seed 1" in err) == ("seed" in how), err
    assert snapshot(out) == before


def test_a_deleted_log_is_refused_and_a_deleted_best_genome_restored(run_folder, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    out = _copy(run_folder, tmp_path / "run")
    (out / "individuals.jsonl").unlink()
    before = snapshot(out)
    assert cli.main(["evolve", "--out", str(out), "--resume", "evolve.generations=4"]) == 2
    assert "individuals.jsonl: missing, but the checkpoint covers 3 generation(s)" in one_error(capsys)
    assert snapshot(out) == before
    out = _copy(run_folder, tmp_path / "run2")
    good = (out / "best_genome.json").read_bytes()
    (out / "best_genome.json").unlink()
    assert cli.main(["evolve", "--out", str(out), "--resume"]) == 0
    assert (out / "best_genome.json").read_bytes() == good


def test_a_resume_with_nothing_to_do_says_so_and_writes_nothing(run_folder, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    out = _copy(run_folder, tmp_path / "run")
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    assert cli.main(["evolve", "--out", str(out), "--resume"]) == 0
    err = capsys.readouterr().err
    assert f"nothing to do: {out} already holds all 3 generations" in err and "wrote" not in err and "0/3" not in err, err
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before


def test_best_genome_names_the_generation_that_scored(run_folder):
    doc = json.loads((run_folder / "best_genome.json").read_text())
    rows = [json.loads(x) for x in (run_folder / "individuals.jsonl").read_text().splitlines()]
    best = doc["runs"][0]
    scored = [r["generation"] for r in rows if best["distance_m"] in r["distance"][0]]
    assert doc["generations_done"] == 3 and best["generation"] == scored[0]
    assert best["generation"] < 2  # this stub run's best was scored before its last generation


# ---------------------------------------------------------------------------------------------
# Silent wrong results: studies


def test_evolve_refuses_a_study_s_evolution_and_a_sweep_s_arm(tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    study = tmp_path / "study"
    reproduce.run(study_config.load_study(scale="quick", overrides=STUB[1:]), study, log=lambda line: None, until="evolve")
    sweep_file = tmp_path / "two.yaml"
    sweep_file.write_text(SWEEP)
    evolve.run_sweep(config.load_sweep(sweep_file), tmp_path / "sweep")
    before = snapshot(tmp_path)
    for argv, message in (
        (["evolve", "--out", str(study / "evolution"), "--resume", "evolve.generations=5"],
         f"{study / 'evolution'} lies inside the study {study}"),
        (["evolve", "--out", str(study / "evolution" / "adapt_in_evo"), *STUB], "lies inside the study"),
        (["evolve", "--out", str(tmp_path / "sweep" / "a"), *STUB], "is the arm a of the sweep"),
    ):
        assert cli.main(argv) == 2, argv
        assert message in one_error(capsys)
    assert snapshot(tmp_path) == before


HOLDER = """
import sys
from mjx_fable import files
with files.folder_lock(sys.argv[1], "the-study"):
    print("locked", flush=True)
    sys.stdin.read()
"""


def test_the_folder_lock_covers_the_folders_inside_and_around_it(tmp_path):
    outer = tmp_path / "study"
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(outer)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(files.FileError, match=f"lies inside {outer}, which another mjx-fable process is writing "
                                                  f"\\(pid {holder.pid}: the-study"):
            with files.folder_lock(outer / "sub" / "deeper"):
                pass
        assert not (outer / "sub").exists()  # refused before it was created
    finally:
        holder.kill()
        holder.wait()
    with files.folder_lock(outer / "sub"):  # the holder is gone; and this process may nest its own locks
        with files.folder_lock(outer / "sub" / "inner"):
            pass
    inner = subprocess.Popen([sys.executable, "-c", HOLDER, str(outer / "a" / "b")], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert inner.stdout.readline().strip() == "locked"
        with pytest.raises(files.FileError, match=f"holds {outer / 'a' / 'b'}, which another mjx-fable process"):
            with files.folder_lock(outer):
                pass
    finally:
        inner.kill()
        inner.wait()


def test_reproduce_refuses_a_comparison_folder(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli.main(["compare", str(S1), str(S5), "--out", str(out)]) == 0
    capsys.readouterr()
    before = snapshot(out)
    assert cli.main(["reproduce", "--scale", "quick", "--out", str(out)]) == 2
    assert "holds compare.json but no study.yaml: it is not a reproduce folder" in one_error(capsys)
    assert snapshot(out) == before


def test_redo_evolve_evolves_again_and_keeps_the_old_evolution(tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    out = tmp_path / "study"
    args = ["reproduce", "--scale", "quick", "--out", str(out), "--until", "evolve", *STUB[1:]]
    assert cli.main(args) == 0
    old = snapshot(out / "evolution")
    assert cli.main([*args, "--redo", "evolve"]) == 0
    err = capsys.readouterr().err
    kept = [p for p in out.iterdir() if p.name.startswith("evolution.before-redo-")]
    assert len(kept) == 1 and snapshot(kept[0]) == old and f"the previous evolution is kept as {kept[0]}" in err
    assert (out / "evolution" / "checkpoint.npz").is_file()  # evolved again, from generation 0
    assert json.loads((out / "stages.json").read_text())["evolve"]["done"]
    # --until's closing line names what has not run, not a report that does not exist.
    assert "stopped: " in err and "report not run yet" in err.replace("videos, report", "report") and "report in" not in err


# ---------------------------------------------------------------------------------------------
# Silent wrong results: outputs


def test_evaluate_refuses_options_of_the_other_mode(run_folder, tmp_path, capsys):
    for argv, message in (
        (["evaluate", str(run_folder), "--csv", str(tmp_path / "t.csv")], "--csv: writes the per-rollout table of a test"),
        (["evaluate", str(run_folder), "--experiment", "base", "--json", str(tmp_path / "t.json")],
         "--json: not with --experiment"),
        (["evaluate", str(run_folder), "--experiment", "grid", "--repeats", "3"], "--repeats: not with --experiment"),
        (["evaluate", str(run_folder), "--scale", "quick"], "--scale: sizes the study's tests"),
        (["evaluate", str(run_folder), "--json", str(tmp_path)], f"--json {tmp_path}: is a folder"),
    ):
        assert cli.main(argv) == 2, argv
        assert message in one_error(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_compare_labels_with_a_pipe_keep_the_tables_whole_and_the_table_is_printed(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli.main(["compare", f"{S1}=a|b", f"{S5}=c", "--out", str(out)]) == 0
    cap = capsys.readouterr()
    rows = [ln for ln in (out / "compare.md").read_text().split("## Distance per test")[1].split("## Falls")[0].splitlines()
            if ln.startswith("| a")]
    # 9 cells (group, runs, six tests, grid q25): 10 cell borders, the label's | escaped
    assert len(rows) == 2 and all(r.replace("\\|", "").count("|") == 10 for r in rows), rows
    assert "a|b: adapt_in_evo" in cap.out and "distance per test" in cap.out  # the table, printed


def test_render_checks_its_options_before_the_rollout(run_folder, tmp_path, monkeypatch, capsys):
    def no_rollout(*a, **k):
        raise AssertionError("evaluated although an option is bad")

    monkeypatch.setattr(render, "genome_trace", no_rollout)
    for argv, message in (
        (["--size", "100000x100000"], "--size: width and height must be even and lie in [16, 4096]"),
        (["--damping", "nan"], "--damping: must lie in [0, 10] N m s/rad, got nan"),
        (["--damping", "1e9"], "--damping: must lie in [0, 10] N m s/rad"),
        (["--noise", "-1"], "--noise: must lie in [0, 1]"),
        (["--seconds", "2", "--friction", "0:1,2:0"], "--friction: the switch at 2 s lies at or past the rollout's end"),
        (["--out", str(tmp_path)], "--out"),
    ):
        assert cli.main(["render", str(run_folder), *argv, *(["--out", str(tmp_path / "v.gif")] if "--out" not in argv
                                                                else [])]) == 2, argv
        assert message in one_error(capsys), argv
    assert render.check_schedule(((0.0, 1.0), (1.98, 0.0)), 2.0) is None  # a switch in the last step is inside


# ---------------------------------------------------------------------------------------------
# What a new user trips on


LIGHT = """
import sys
from mjx_fable import cli
try:
    cli.main(sys.argv[1:])
except SystemExit:
    pass
print(sorted(m for m in ("jax", "mujoco", "pandas", "matplotlib", "numpy", "scipy", "rich") if m in sys.modules))
"""


@pytest.mark.parametrize("argv", [["--help"], ["evolve", "--help"], ["evolv"], ["evolve", "--bogus"], ["render"]])
def test_help_and_argument_errors_load_none_of_the_heavy_stack(argv):
    p = subprocess.run([sys.executable, "-c", LIGHT, *argv], capture_output=True, text=True, timeout=120)
    assert p.stdout.strip().splitlines()[-1] == "[]", (p.stdout[-500:], p.stderr[-500:])


def test_errors_name_the_users_files_not_internals(tmp_path, capsys):
    sweep_file = tmp_path / "two.yaml"
    sweep_file.write_text(SWEEP)
    for argv, message in (
        (["evaluate", str(GENOME), "--config", str(sweep_file)], "is a sweep (it has an `arms` section), and this command "
                                                                  "takes one run's config"),
        (["reproduce", "--config", str(CONFIGS / "quick.yaml"), "--out", str(tmp_path / "s")],
         "is not a study: a study file is a sweep with the arms adapt_after_evo and adapt_in_evo"),
    ):
        assert cli.main(argv) == 2
        err = one_error(capsys)
        assert message in err and "load_sweep" not in err and "got None" not in err, err


def test_evolve_says_what_a_generation_evaluates_before_it_starts(tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    starts = []
    evolve.run(config.load(None, STUB), tmp_path / "r", started=lambda g, total: starts.append((g, total)))
    assert starts == [(0, 3), (1, 3), (2, 3)]
    assert cli.main(["evolve", "--out", str(tmp_path / "c"), *STUB]) == 0
    err = capsys.readouterr().err
    first = err.index("generation 0: evaluating 4 rollouts (the first generation compiles")
    assert first < err.index("gen   0 ")  # printed before the generation's result line


def test_a_study_duration_alone_scales_its_window_and_switches():
    s = study_config.load_tests(["study.dynamic_duration=6", "study.base_duration=6"])
    assert s.dynamic_window == (2.5, 6.0) and s.dynamic_schedule == ((0.0, 1.0), (2.5, 0.0), (5.0, 0.5))
    assert s.base_window == (3.0, 5.0) and s.grid_window == study_config.StudyConfig().grid_window
    given = study_config.load_tests(["study.dynamic_duration=6", "study.dynamic_window=[1,6]"])
    assert given.dynamic_window == (1.0, 6.0) and given.dynamic_schedule == ((0.0, 1.0), (2.5, 0.0), (5.0, 0.5))
    quick = study_config.load_tests(scale="quick")
    assert quick.grid_robots == study_config.QUICK["study"]["grid_robots"] and quick.dynamic_duration == study_config.QUICK["study"]["dynamic_duration"]
    # The preset's window scaled to the new duration, its start on a whole control step (20 ms, rounded down).
    q = study_config.QUICK["study"]
    start = math.floor(q["dynamic_window"][0] * 3.0 / q["dynamic_duration"] / 0.02 + 1e-9) * 0.02
    got = study_config.load_study(scale="quick", overrides=["study.dynamic_duration=3"]).study.dynamic_window
    assert got == pytest.approx((start, 3.0))


def test_run_folder_of_sees_a_study_two_levels_up(tmp_path, capsys):
    study = _copy_study(S1, tmp_path / "study")
    for target in (study / "grid" / "table.csv", study / "study.yaml"):
        with pytest.raises(files.FileError, match=f"exists in the run or study folder {study}"):
            files.check_replaceable(target)
    assert files.run_folder_of(study / "grid" / "table.csv") == study
    assert cli.main(["evaluate", str(GENOME), "--experiment", "grid", "--csv", str(study / "grid" / "table.csv")]) == 2
    assert "exists in the run or study folder" in one_error(capsys)


def test_the_attack_script_lists_every_attack_once_with_its_runner(monkeypatch):
    """scripts/attacks.py reruns the issue's attacks (it is a script, not part of the suite): its list is
    well formed and covers every section of the issue."""
    spec = importlib.util.spec_from_file_location("attacks", ROOT / "scripts" / "attacks.py")
    attacks = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "attacks", attacks)  # (its dataclasses look their module up)
    spec.loader.exec_module(attacks)
    names = [a.name for a in attacks.ATTACKS]
    assert len(names) == len(set(names)) >= 60
    assert {a.section.split(":")[0] for a in attacks.ATTACKS} == {"Data lost", "Tracebacks", "Silent wrong", "New user"}
    assert all(callable(a.run) for a in attacks.ATTACKS)
    assert set(attacks.CLASSES) == {"clear-error", "correct", "traceback", "silent-wrong", "lost"}
