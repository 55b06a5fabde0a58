"""Issue 18's data-loss and option items: one writer per output folder (a real second process holds the
lock), no run or study file replaced without --force, names that stay inside runs/, reproduce refusing
a folder of another kind or scale, `--scale quick` on top of every config, friction schedules and lists
checked, a broken --cache-dir warned about, overrides anywhere, and a run extended by raising
evolve.generations on resume. docs/reliability.md lists these beside the other faults.

The evolutions are the bowl stub's (tests/_stubs.py), so each compiles in seconds; every refusal here
comes before anything is compiled."""

import json
import os
import pathlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from _stubs import use_bowl
from mjx_fable import cache, cli, config, evolve, files, runfolder
from mjx_fable import study_config
from mjx_fable.study import reproduce

HERE = Path(__file__).resolve().parent
CONFIGS = HERE.parent / "configs"
STUB = ["name=stub", "rollout.duration=0.2", "evolve.generations=3", "evolve.population=4"]
SWEEP = """name: two
evolve: {generations: 2, population: 4}
rollout: {duration: 0.2}
arms:
  a: {evolve: {seed: 0}}
  b: {evolve: {seed: 1}}
"""


def content(folder: Path) -> dict:
    """A run folder's files: logs without their wall times, npz files as their arrays, the rest as bytes."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        rel = str(p.relative_to(folder))
        if p.suffix == ".jsonl":
            out[rel] = [{k: v for k, v in json.loads(x).items() if k != "wall_s"} for x in p.read_text().splitlines()]
        elif p.suffix == ".npz":
            out[rel] = {k: (v.dtype.str, v.shape, v.tobytes()) for k, v in files.load_npz(p, "npz")[0].items()}
        else:
            out[rel] = p.read_bytes()
    return out


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def one_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ": error: " in ln]
    assert len(lines) == 1 and err.rstrip().endswith(lines[0]), err
    return lines[0]


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    """A finished 3-generation stub run."""
    out = tmp_path_factory.mktemp("hardening") / "run"
    with pytest.MonkeyPatch.context() as mp:
        use_bowl(mp)
        evolve.run(config.load(None, STUB), out)
    return out


def _copy(src: Path, tmp_path: Path, name: str = "run") -> Path:
    out = tmp_path / name
    shutil.copytree(src, out)
    return out


# ---------------------------------------------------------------------------------------------
# Item 1: one writer per output folder

HOLDER = """
import sys
from contextlib import ExitStack
from mjx_fable import files
with ExitStack() as stack:
    for folder in sys.argv[1:]:
        stack.enter_context(files.folder_lock(folder, "the-holding-command"))
    print("locked", flush=True)
    sys.stdin.read()
"""


def test_a_second_writer_is_refused_while_another_process_holds_the_folder(run_folder, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    run = _copy(run_folder, tmp_path)
    fresh, study, bench_dir = tmp_path / "fresh", tmp_path / "study", tmp_path / "bench"
    sweep_file = tmp_path / "two.yaml"
    sweep_file.write_text(SWEEP)
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(run), str(fresh), str(study), str(bench_dir)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = snapshot(run)
        for argv, folder in (
            (["evolve", "--out", str(run), "--resume"], run),  # a resume beside a running writer
            (["evolve", "--out", str(fresh), *STUB], fresh),
            (["evolve", "--config", str(sweep_file), "--out", str(fresh)], fresh),  # a sweep
            (["reproduce", "--scale", "quick", "--out", str(study)], study),
            (["bench", "--batches", "1", "--out", str(bench_dir / "b.json")], bench_dir),
        ):
            assert cli.main(argv) == 2, argv
            err = one_error(capsys)
            assert f"output folder {folder} is in use by another mjx-fable process" in err, err
            assert f"pid {holder.pid}: the-holding-command" in err, err
        assert snapshot(run) == before and [p.name for p in fresh.iterdir()] == [files.LOCK_FILE]  # the holder's
    finally:
        holder.kill()  # SIGKILL: no cleanup runs in the holder
        holder.wait()
    assert (run / files.LOCK_FILE).is_file()  # the killed holder's lock file stays, but not its lock:
    assert cli.main(["evolve", "--out", str(run), "--resume", "evolve.generations=4"]) == 0
    assert not (run / files.LOCK_FILE).exists()  # removed by the holder that released it
    assert len((run / "generations.jsonl").read_text().splitlines()) == 4


def test_a_lock_is_exclusive_within_one_process_too_and_released_on_error(tmp_path):
    with files.folder_lock(tmp_path / "f"):
        with pytest.raises(files.FileError, match="is in use by another mjx-fable process"):
            with files.folder_lock(tmp_path / "f"):
                pass
    with pytest.raises(RuntimeError):
        with files.folder_lock(tmp_path / "f"):
            raise RuntimeError
    with files.folder_lock(tmp_path / "f"):  # free again
        assert json.loads((tmp_path / "f" / files.LOCK_FILE).read_text())["pid"] == os.getpid()
    assert not (tmp_path / "f").exists()  # the lock created the folder, and removed it empty


# ---------------------------------------------------------------------------------------------
# Item 2: no run or study file replaced without --force


def test_an_output_never_replaces_a_file_of_a_run_without_force(run_folder, tmp_path, capsys):
    run = _copy(run_folder, tmp_path)
    before = snapshot(run)
    for argv, target in (
        (["evaluate", str(run), "--json", str(run / "best_genome.json")], run / "best_genome.json"),
        (["evaluate", str(run), "--experiment", "base", "--csv", str(run / "config.yaml")], run / "config.yaml"),
        (["bench", "--batches", "1", "--out", str(run / "generations.jsonl")], run / "generations.jsonl"),
    ):
        assert cli.main(argv) == 2, argv
        err = one_error(capsys)
        assert f"{target} exists in the run or study folder {run}" in err and "--force" in err, err
    assert snapshot(run) == before
    files.check_replaceable(run / "best_genome.json", force=True)  # the flag lets it through
    files.check_replaceable(run / "new.json")  # a new file in a run folder is fine
    other = tmp_path / "elsewhere.json"
    other.write_text("{}")
    files.check_replaceable(other)  # and so is a file outside any run or study


def test_a_fresh_evolve_refuses_a_folder_of_another_kind(run_folder, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    study = tmp_path / "study"
    study.mkdir()
    (study / reproduce.STUDY_FILE).write_text(study_config.dump_study(study_config.load_study(scale="quick")))
    sweep_file = tmp_path / "two.yaml"
    sweep_file.write_text(SWEEP)
    run = _copy(run_folder, tmp_path)
    (run / "checkpoint.npz").unlink()
    (run / "checkpoint.prev.npz").unlink()  # a run without a checkpoint: a sweep still may not start in it
    for argv, folder, holds in ((["evolve", "--out", str(study), *STUB], study, "study.yaml"),
                                (["evolve", "--config", str(sweep_file), "--out", str(run)], run, "config.yaml")):
        before = snapshot(folder)
        assert cli.main(argv) == 2, argv
        assert f"{folder} holds {holds} of another run, sweep or study" in one_error(capsys)
        assert snapshot(folder) == before


# ---------------------------------------------------------------------------------------------
# Item 3: names that become paths


@pytest.mark.parametrize("text", ["name: ../../evil\n", "name: a/b\n", "name: .hidden\n",
                                  "name: ../up\narms:\n  a: {}\n"])
def test_a_name_that_would_leave_runs_is_refused(text, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)  # (were it not refused, a stub run this small would write outside runs/)
    work = tmp_path / "deep" / "work"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    cfg = work / "evil.yaml"
    cfg.write_text(text)
    assert cli.main(["evolve", "--config", str(cfg), *STUB[1:], "evolve.generations=1"]) == 2
    assert "name: must be letters, digits, '_' or '-' (it names a folder)" in one_error(capsys)
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["deep", "evil.yaml", "work"]  # nothing written


# ---------------------------------------------------------------------------------------------
# Item 4: reproduce refuses a folder of another kind or scale


def _done_study(tmp_path: Path, scale: str) -> Path:
    """A study folder of `scale` whose every stage is recorded as done (so a run that is not refused
    returns at once)."""
    out = tmp_path / f"study_{scale}"
    out.mkdir()
    (out / reproduce.STUDY_FILE).write_text(study_config.dump_study(study_config.load_study(scale=scale)))
    done = {"done": True, "wall_s": 1.0, "finished": "2026-12-16 00:00:00", "machine": {}, "summary": {}}
    files.write_json(out / reproduce.STAGES_FILE, {"machine": {}, **{s: done for s in reproduce.STAGES}})
    return out


def test_reproduce_refuses_an_evolve_folder_and_a_study_of_the_other_scale(run_folder, tmp_path, capsys):
    run = _copy(run_folder, tmp_path)
    before = snapshot(run)
    assert cli.main(["reproduce", "--scale", "quick", "--out", str(run)]) == 2
    assert f"{run} holds config.yaml but no study.yaml: it is not a reproduce folder" in one_error(capsys)
    assert snapshot(run) == before
    for saved, asked in (("quick", "paper"), ("paper", "quick")):
        out = _done_study(tmp_path, saved)
        before = snapshot(out)
        assert cli.main(["reproduce", "--scale", asked, "--out", str(out)]) == 2
        assert f"--scale {asked}: {out} holds a {saved}-scale study" in one_error(capsys)
        assert snapshot(out) == before
        assert cli.main(["reproduce", "--out", str(out)]) == 0  # without --scale it continues (all done here)
        assert f"({saved} scale" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Item 5: --scale quick on top of every config file


@pytest.mark.parametrize("path", [None, CONFIGS / "paper_both.yaml", CONFIGS / "reproduce_robust.yaml"])
def test_quick_scale_applies_on_top_of_every_study_config(path, tmp_path):
    q = study_config.QUICK
    study = study_config.load_study(path, scale="quick")
    for arm, cfg in study.sweep.arms:
        assert (cfg.evolve.generations, cfg.evolve.population, cfg.rollout.duration) == \
            (q["evolve"]["generations"], q["evolve"]["population"], q["rollout"]["duration"]), arm
    assert study.study.grid_robots == q["study"]["grid_robots"]
    assert study.study.dynamic_duration == q["study"]["dynamic_duration"]
    # Arms' own sizes give way to the preset too; overrides beat it.
    text = (CONFIGS / "paper_both.yaml").read_text().replace("evolve: {evolve_pid: false}",
                                                              "evolve: {evolve_pid: false, population: 12}")
    (tmp_path / "arms.yaml").write_text(text)
    s = study_config.load_study(tmp_path / "arms.yaml", ["arms.adapt_after_evo.evolve.population=8", "evolve.generations=2"],
                          scale="quick")
    assert s.sweep.arm("adapt_in_evo").evolve.population == q["evolve"]["population"]
    assert s.sweep.arm("adapt_after_evo").evolve.population == 8
    assert {c.evolve.generations for _, c in s.sweep.arms} == {2}
    # The resolved study reads back equal at its scale (the preset is not applied twice), and only at it.
    (tmp_path / "study.yaml").write_text(study_config.dump_study(s))
    assert study_config.load_study(tmp_path / "study.yaml", scale="quick") == s
    with pytest.raises(config.ConfigError, match="is a resolved quick-scale study, not paper"):
        study_config.load_study(tmp_path / "study.yaml", scale="paper")


def test_reproduce_prints_the_sizes_that_will_run(run_folder, tmp_path, capsys):
    run = _copy(run_folder, tmp_path)  # refused after the header: nothing runs
    assert cli.main(["reproduce", "--scale", "quick", "--config", str(CONFIGS / "paper_both.yaml"), "--out", str(run)]) == 2
    err = capsys.readouterr().err
    for arm in study_config.STUDY_ARMS:
        assert f"{arm}: 6 generations x 8 individuals x 1 variants x 10 s" in err, err
    assert "grid 4 robots x 3 frictions x 2 x 10 s" in err, err


# ---------------------------------------------------------------------------------------------
# Item 6: friction schedules and lists


def test_a_friction_switch_past_the_horizon_and_an_empty_list_item_are_errors(run_folder, tmp_path, capsys):
    for argv, message in (
        (["render", str(run_folder), "--seconds", "1", "--friction", "0:1,0.5:0,50:0.5"],
         "--friction: the switch at 50 s lies at or past the rollout's end (--seconds 1)"),
        (["render", str(run_folder), "--friction", "0:1,,5:0.5"], "--friction: item 2 of '0:1,,5:0.5' is empty"),
        (["evaluate", str(run_folder), "--friction", "0.3,,0.5"], "--friction: item 2 of '0.3,,0.5' is empty"),
        (["evaluate", str(run_folder), "--damping", "0.1,"], "--damping: item 2 of '0.1,' is empty"),
        (["evaluate", str(run_folder), "--experiment", "dynamic", "study.dynamic_duration=60",
          "study.dynamic_window=[10,60]", "study.dynamic_schedule=[[0,1],[50,0],[100,0.5]]"],
         "stay below dynamic_duration"),
    ):
        assert cli.main([*argv, "--out", str(tmp_path / "v.gif")] if argv[0] == "render" else argv) == 2, argv
        assert message in one_error(capsys), argv
    with pytest.raises(config.ConfigError, match="stay below dynamic_duration"):
        study_config.load_study(scale="quick", overrides=["study.dynamic_schedule=[[0,1],[2,0],[10,0.5]]"])


# ---------------------------------------------------------------------------------------------
# Item 7: a cache folder that cannot be used


def test_a_cache_dir_that_is_a_file_or_unwritable_is_warned_about(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("MJX_FABLE_NO_CACHE", raising=False)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert cli.main(["--cache-dir", str(blocker), "evaluate", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert f"warning: compilation cache {blocker}: is not a folder; running without the cache" in err, err
    real = pathlib.Path.write_bytes

    def refuse(self, data):
        if self.name.startswith(".mjx_fable_cache_probe"):
            raise PermissionError(13, "Permission denied")
        return real(self, data)

    monkeypatch.setattr(pathlib.Path, "write_bytes", refuse)  # root ignores chmod
    assert cache.enable(tmp_path / "ro") is None
    assert f"compilation cache {tmp_path / 'ro'}: Permission denied" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Item 10: overrides anywhere


@pytest.mark.parametrize("argv, overrides", [
    (["evolve", "evolve.generations=2", "--out", "X", "evolve.population=4"], ["evolve.generations=2", "evolve.population=4"]),
    (["evaluate", "RUN", "--experiment", "base", "study.base_duration=4"], ["study.base_duration=4"]),
    (["evaluate", "RUN", "rollout.duration=2", "--repeats", "2", "study.grid_robots=3"], ["rollout.duration=2", "study.grid_robots=3"]),
    (["reproduce", "--scale", "quick", "arms.adapt_in_evo.evolve.seed=1", "--out", "X", "evolve.n_runs=2"],
     ["arms.adapt_in_evo.evolve.seed=1", "evolve.n_runs=2"]),
    (["render", "RUN", "--seconds", "2", "robot.cone=elliptic", "--fps", "10", "name=x"], ["robot.cone=elliptic", "name=x"]),
    (["bench", "--batches", "1", "robot.cone=elliptic", "--steps", "2", "cerebellum.max_rfs=8"],
     ["robot.cone=elliptic", "cerebellum.max_rfs=8"]),
])
def test_overrides_are_accepted_anywhere_on_every_command(argv, overrides):
    assert cli.parse_args(argv).overrides == overrides


def test_an_unknown_argument_after_the_options_is_still_refused(capsys):
    for argv in (["evolve", "--out", "X", "--bogus"], ["evaluate", "RUN", "--repeats", "2", "notakey"]):
        with pytest.raises(SystemExit) as e:
            cli.parse_args(argv)
        assert e.value.code == 2
        assert "unrecognized arguments: " + argv[-1] in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Item 11: a finished run extended by raising evolve.generations


def test_raising_generations_on_resume_extends_the_run_to_the_longer_one(run_folder, tmp_path, monkeypatch, capsys):
    use_bowl(monkeypatch)
    longer = tmp_path / "longer"
    evolve.run(config.load(None, [*STUB, "evolve.generations=5"]), longer)
    run = _copy(run_folder, tmp_path)
    before = snapshot(run)
    assert cli.main(["evolve", "--out", str(run), "--resume", "evolve.generations=2"]) == 2
    assert "evolve.generations can be raised on resume, not lowered (saved in" in one_error(capsys)
    assert cli.main(["evolve", "--out", str(run), "--resume", "evolve.generations=5", "evolve.population=6"]) == 2
    assert "only evolve.generations may be raised" in one_error(capsys)
    assert snapshot(run) == before
    assert cli.main(["evolve", "--out", str(run), "--resume", "evolve.generations=5"]) == 0
    assert config.load(run / "config.yaml").evolve.generations == 5  # recorded
    assert content(run) == content(longer)  # exactly the 5-generation run


def test_raising_generations_on_resume_extends_a_sweep(tmp_path, monkeypatch):
    use_bowl(monkeypatch)
    sweep_file = tmp_path / "two.yaml"
    sweep_file.write_text(SWEEP)
    out, longer = tmp_path / "sweep", tmp_path / "longer"
    evolve.run_sweep(config.load_sweep(sweep_file), out)
    evolve.run_sweep(config.load_sweep(sweep_file, ["evolve.generations=3"]), longer)
    assert cli.main(["evolve", "--out", str(out), "--resume", "evolve.generations=3"]) == 0
    assert config.load_sweep(out / runfolder.SWEEP_FILE) == config.load_sweep(sweep_file, ["evolve.generations=3"])
    assert content(out) == content(longer)

