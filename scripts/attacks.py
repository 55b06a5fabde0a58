"""Issue 26's attacks, rerun as a user (or an attacker) would: `python scripts/attacks.py`.

Each attack of the issue runs against the real command line (`mjx_fable.cli.main`, in this process, or a
fresh `python -m mjx_fable.cli` where the process itself matters: start-up time, Ctrl-C) on small real
runs in a temporary folder: a 2-generation evolution of 0.2 s rollouts, a tiny study (the quick preset
shrunk to 0.5 s tests, about a minute), copies of the committed paper-scale studies for `compare`. A full
disk and a read-only folder are real tmpfs mounts where this process may mount them (root), else
simulated (the writer raises ENOSPC / EROFS, as tests/test_hardening2.py does), and the line says so.

Every attack ends in one class:

    clear-error   exit 2 (130 for Ctrl-C) with one line naming the problem, nothing it protects changed
    correct       exit 0 and the result checked (the file restored, the run extended, the table printed...)
    traceback     an exception escaped the command line (or "Traceback" in a process's stderr)
    silent-wrong  anything else: a success that should be a refusal, a wrong or missing line, a wrong result
    lost          a file the attack protects (earlier results) changed or vanished

and the script ends with the counts; its exit status is 1 if any attack is a traceback, silent-wrong or
lost. `--only WORD` runs the attacks whose name holds WORD; `--keep DIR` works in DIR and keeps it.
About 4 minutes on a 2-core CPU with a warm compilation cache (the first run compiles: a few more).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mjx_fable import cli, files, render  # noqa: E402  (the checkout's package, whatever is installed)


CLASSES = ("clear-error", "correct", "traceback", "silent-wrong", "lost")
BAD = ("traceback", "silent-wrong", "lost")
S1 = ROOT / "benchmarks" / "reproduce_paper_cpu_native_fidelity"
S5 = ROOT / "benchmarks" / "reproduce_paper_cpu_native_s5"
RUN = ["name=atk", "rollout.duration=0.2", "evolve.generations=2", "evolve.population=4"]
TINY = [  # the quick preset shrunk further (tests/study/test_reproduce.py's TINY): about a minute
    "evolve.generations=2", "evolve.population=4", "rollout.duration=0.5", "cerebellum.max_rfs=8",
    "study.select_top=2", "study.select_repeats=2", "study.max_batch=4",
    "study.base_repeats=2", "study.base_duration=0.5", "study.base_window=[0.2,0.5]",
    "study.grid_robots=3", "study.grid_repeats=2", "study.grid_duration=0.5", "study.grid_window=[0.2,0.5]",
    "study.dynamic_repeats=2", "study.dynamic_duration=0.5", "study.dynamic_window=[0.2,0.5]",
    "study.dynamic_schedule=[[0,1.0],[0.2,0.0],[0.36,0.5]]", "study.trace_every=5",
]


@dataclass
class Result:
    rc: int | None
    out: str
    err: str
    exc: BaseException | None = None
    seconds: float = 0.0


@dataclass
class Verdict:
    cls: str
    detail: str


@dataclass
class Attack:
    section: str
    name: str
    run: Callable[["Lab"], Verdict]


@dataclass
class Lab:
    """The temporary folder, the shared runs (made once, copied per attack) and the mounts."""

    root: Path
    mounts: list = field(default_factory=list)
    cache: dict = field(default_factory=dict)

    def path(self, name: str) -> Path:
        p = self.root / name
        n = 1
        while p.exists():
            n += 1
            p = self.root / f"{name}{n}"
        return p

    # --- running the command line

    def cli(self, argv: list[str], env: dict | None = None) -> Result:
        """cli.main(argv) in this process, stdout and stderr captured; an escaped exception is kept."""
        old = {k: os.environ.get(k) for k in (env or {})}
        out, err = io.StringIO(), io.StringIO()
        t0 = time.perf_counter()
        try:
            os.environ.update(env or {})
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    rc = cli.main([str(a) for a in argv])
                    exc = None
                except SystemExit as e:  # argparse's errors
                    rc, exc = (e.code if isinstance(e.code, int) else 2), None
                except BaseException as e:  # noqa: BLE001 - a traceback is what this script looks for
                    rc, exc = None, e
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        return Result(rc, out.getvalue(), err.getvalue(), exc, time.perf_counter() - t0)

    def process(self, argv: list[str], env: dict | None = None, timeout: float = 600) -> Result:
        """`python -m mjx_fable.cli ARGV` in a fresh process."""
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "mjx_fable.cli", *map(str, argv)], capture_output=True, text=True,
                           timeout=timeout, env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})
        return Result(p.returncode, p.stdout, p.stderr, None, time.perf_counter() - t0)

    # --- shared runs

    def run_folder(self) -> Path:
        """A finished 2-generation evolution (real physics, 0.2 s rollouts)."""
        if "run" not in self.cache:
            out = self.root / "shared_run"
            r = self.cli(["evolve", "--out", out, *RUN])
            assert r.rc == 0, r.err[-2000:]
            self.cache["run"], self.cache["run_err"] = out, r.err
        return self.copy(self.cache["run"], "run")

    def tiny_study(self) -> Path:
        if "study" not in self.cache:
            out = self.root / "shared_study"
            r = self.cli(["reproduce", "--scale", "quick", "--out", out, *TINY])
            assert r.rc == 0, r.err[-2000:]
            self.cache["study"] = out
        return self.copy(self.cache["study"], "study")

    def copy(self, src: Path, name: str) -> Path:
        dst = self.path(name)
        shutil.copytree(src, dst)
        return dst

    def compare_copy(self, src: Path, name: str) -> Path:
        """What compare reads of a committed study: study.yaml and the three test tables."""
        dst = self.path(name)
        for rel in ("study.yaml", "base/table.csv", "grid/table.csv", "dynamic/table.csv"):
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(src / rel, dst / rel)
        return dst

    # --- mounts (root only), else simulations

    def tmpfs(self, name: str, size_kb: int, read_only: bool = False) -> Path | None:
        """A fresh tmpfs of `size_kb` kB (remounted read-only with `read_only`), or None without permission."""
        if os.geteuid() != 0 or not shutil.which("mount"):
            return None
        path = self.path(name)
        path.mkdir()
        if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(path)],
                          capture_output=True).returncode:
            path.rmdir()
            return None
        self.mounts.append(path)
        if read_only and subprocess.run(["mount", "-o", "remount,ro", str(path)], capture_output=True).returncode:
            return None
        return path

    def unmount(self) -> None:
        for path in reversed(self.mounts):
            subprocess.run(["umount", "-l", str(path)], capture_output=True)
        self.mounts.clear()


def fill(folder: Path, leave_kb: int) -> None:
    """Fill a tmpfs until about `leave_kb` kB are free."""
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    with open(folder / "filler", "wb") as f:
        with contextlib.suppress(OSError):
            f.write(b"\0" * max(0, free - leave_kb * 1024))


@contextlib.contextmanager
def simulated_read_only(folder: Path):
    """Creating or removing a file under `folder` fails with EROFS (the probe's cleanup included)."""
    real_open, real_unlink, real_mkdir = files._open, Path.unlink, Path.mkdir
    root = folder.absolute()

    def inside(p) -> bool:
        return Path(p).absolute().is_relative_to(root)

    def ro_open(p, mode="r", *a, **k):
        if inside(p) and any(c in mode for c in "wax+"):
            raise OSError(errno.EROFS, "Read-only file system")
        return real_open(p, mode, *a, **k)

    def ro_unlink(self, missing_ok=False):
        if inside(self):
            raise OSError(errno.EROFS, "Read-only file system")
        return real_unlink(self, missing_ok=missing_ok)

    def ro_mkdir(self, *a, **k):
        if inside(self) and not self.exists():
            raise OSError(errno.EROFS, "Read-only file system")
        return real_mkdir(self, *a, **k)

    files._open, Path.unlink, Path.mkdir = ro_open, ro_unlink, ro_mkdir
    try:
        yield
    finally:
        files._open, Path.unlink, Path.mkdir = real_open, real_unlink, real_mkdir


@contextlib.contextmanager
def simulated_full_disk():
    """Every write fails with ENOSPC, and ffmpeg leaves a cut file without a word (imageio-ffmpeg's way)."""
    real_open, real_encode = files._open, render._encode

    def full_open(p, mode="r", *a, **k):
        if any(c in mode for c in "wax+"):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_open(p, mode, *a, **k)

    def cut_encode(tmp, video, fps):
        real_encode(tmp, video, fps)
        tmp.write_bytes(tmp.read_bytes()[:1000])

    files._open, render._encode = full_open, cut_encode
    try:
        yield
    finally:
        files._open, render._encode = real_open, real_encode


# ---------------------------------------------------------------------------------------------
# Judging


def snapshot(*paths: Path) -> dict:
    out = {}
    for path in paths:
        if path.is_file():
            out[str(path)] = path.read_bytes()
        elif path.is_dir():
            out.update({str(p): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()})
    return out


def _escaped(r: Result) -> str | None:
    if r.exc is not None:
        return f"{type(r.exc).__name__}: {str(r.exc).splitlines()[0] if str(r.exc) else ''}"
    if "Traceback (most recent call last)" in r.err:
        return r.err.strip().splitlines()[-1]
    return None


def _lost(before: dict | None, allow: tuple[str, ...] = ()) -> str | None:
    if before is None:
        return None
    now = {k: (Path(k).read_bytes() if Path(k).is_file() else None) for k in before}
    changed = [k for k, v in now.items() if v != before[k] and not any(a in k for a in allow)]
    return f"{len(changed)} protected file(s) changed or gone, e.g. {changed[0]}" if changed else None


def refused(r: Result, pattern: str, before: dict | None = None, rc: int = 2, allow: tuple[str, ...] = ()) -> Verdict:
    """A refusal: exit `rc`, exactly one error line, the last one printed, matching `pattern`; nothing
    protected changed."""
    if (why := _escaped(r)) is not None:
        return Verdict("traceback", why)
    if (why := _lost(before, allow)) is not None:
        return Verdict("lost", why)
    said = [ln for ln in r.err.splitlines() if ": error: " in ln or ": interrupted; " in ln]
    last = r.err.strip().splitlines()[-1] if r.err.strip() else ""
    if r.rc != rc:
        return Verdict("silent-wrong", f"exit {r.rc}, expected {rc} ({last[:160]})")
    if len(said) != 1 or said[0] != last or not re.search(pattern, said[0]):
        return Verdict("silent-wrong", f"expected one last line matching {pattern!r}, got {said or last[:200]!r}")
    return Verdict("clear-error", said[0].split(": ", 1)[1][:150])


def correct(r: Result, check: Callable[[], str | None], before: dict | None = None, allow: tuple[str, ...] = ()
            ) -> Verdict:
    """A success: exit 0 and `check()` returns None (else what is wrong), nothing protected changed."""
    if (why := _escaped(r)) is not None:
        return Verdict("traceback", why)
    if (why := _lost(before, allow)) is not None:
        return Verdict("lost", why)
    if r.rc != 0:
        last = r.err.strip().splitlines()[-1] if r.err.strip() else ""
        return Verdict("silent-wrong", f"exit {r.rc}: {last[:200]}")
    wrong = check()
    return Verdict("silent-wrong", wrong) if wrong else Verdict("correct", "")


# ---------------------------------------------------------------------------------------------
# The attacks, in the order


def a_compare_over_comparison(lab: Lab) -> Verdict:
    out = lab.path("cmp")
    assert lab.cli(["compare", f"{S1}=A", f"{S5}=B", "--out", out]).rc == 0
    before = snapshot(out)
    return refused(lab.cli(["compare", f"{S5}=C", f"{S1}=D", "--out", out]), "holds a comparison", before)


def _valid_mp4(path: Path) -> bool:
    try:
        return render._frames_in(path) > 0
    except Exception:  # noqa: BLE001
        return False


def a_redo_figures_full_disk(lab: Lab, stage: str = "figures") -> Verdict:
    study = lab.tiny_study()
    size_kb = sum(p.stat().st_size for p in study.rglob("*") if p.is_file()) // 1024
    disk = lab.tmpfs(f"full_{stage}", size_kb + 2048)
    if disk is not None:
        study = Path(shutil.copytree(study, disk / "study"))
        fill(disk, 24 if stage == "videos" else 64)
        how = "a real full tmpfs"
    videos = sorted((study / "videos").glob("*.mp4"))
    before = snapshot(study / "videos", study / "figures")
    if disk is None:
        with simulated_full_disk():
            r = lab.cli(["reproduce", "--out", study, "--redo", stage])
        how = "simulated"
    else:
        r = lab.cli(["reproduce", "--out", study, "--redo", stage])
    v = refused(r, "No space left on device|disk is full|video encoder failed", before)
    stages = json.loads((study / "stages.json").read_text()) if (study / "stages.json").is_file() else {}
    if v.cls == "clear-error" and (stages.get(stage, {}).get("done") or not all(_valid_mp4(p) for p in videos)):
        return Verdict("silent-wrong" if stages.get(stage, {}).get("done") else "lost",
                       f"stage recorded done or a video unplayable ({how})")
    return Verdict(v.cls, f"{v.detail} ({how})")


def a_redo_videos_full_disk(lab: Lab) -> Verdict:
    return a_redo_figures_full_disk(lab, "videos")


def a_render_over_video_full_disk(lab: Lab) -> Verdict:
    disk = lab.tmpfs("full_render", 512)
    folder = disk if disk is not None else lab.path("render_full")
    folder.mkdir(exist_ok=True)
    good = folder / "x.mp4"
    assert lab.cli(["render", S1 / "base" / "traces.npz", "--trace", "adapt_in_evo", "--size", "64x48",
                    "--out", good]).rc == 0
    before = snapshot(good)
    argv = ["render", S1 / "base" / "traces.npz", "--trace", "adapt_after_evo", "--size", "320x240", "--out", good]
    if disk is not None:
        fill(disk, 16)
        r, how = lab.cli(argv), "a real full tmpfs"
    else:
        with simulated_full_disk():
            r, how = lab.cli(argv), "simulated"
    v = refused(r, "cannot write .*x.mp4|No space left|not writable", before)
    if v.cls == "clear-error" and not _valid_mp4(good):
        return Verdict("lost", "the old video no longer plays")
    return Verdict(v.cls, f"{v.detail} ({how})")


def a_newer_checkpoint(lab: Lab) -> Verdict:
    import numpy as np

    run = lab.run_folder()
    ck = run / "checkpoint.npz"
    arrays = {**files.load_npz(ck, "checkpoint")[0], files._NPZ_VERSION: np.asarray(2)}
    arrays[files._CHECKSUM] = np.asarray(files._digest(arrays))
    with open(ck, "wb") as f:
        np.savez(f, **arrays)
    before = snapshot(run)
    return refused(lab.cli(["evolve", "--out", run, "--resume", "evolve.generations=3"]), "newer mjx_fable", before)


def a_deep_yaml(lab: Lab) -> Verdict:
    f = lab.path("deep.yaml")
    f.write_text("evolve: " + "[" * 20000 + "]" * 20000 + "\n")
    return refused(lab.cli(["evolve", "--config", f, "--out", lab.path("x")]), "nested more than 32 levels")


def a_deep_override(lab: Lab) -> Verdict:
    return refused(lab.cli(["evolve", "evolve.population=" + "[" * 20000 + "]" * 20000, "--out", lab.path("x")]),
                   "override evolve.population: cannot parse")


def a_deep_genome(lab: Lab) -> Verdict:
    folder = lab.path("deep_genome")
    folder.mkdir()
    (folder / "best_genome.json").write_text('{"runs": ' + "[" * 200000 + "]" * 200000 + "}")
    return refused(lab.cli(["evaluate", folder]), "nested too deeply")


def a_ctrl_c(lab: Lab) -> Verdict:
    """A real SIGINT to `mjx-fable evolve` after its first generation; then --resume finishes the run."""
    out = lab.path("ctrlc")
    p = subprocess.Popen([sys.executable, "-m", "mjx_fable.cli", "evolve", "--out", str(out), *RUN[:-2],
                          "evolve.generations=8", "evolve.population=4"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    err = []
    for line in p.stderr:
        err.append(line)
        if line.startswith("gen   0"):
            p.send_signal(signal.SIGINT)
            break
    rest = p.communicate(timeout=600)[1]
    r = Result(p.returncode, "", "".join(err) + rest)
    v = refused(r, "interrupted; --resume continues", rc=130)
    if v.cls != "clear-error":
        return v
    r2 = lab.cli(["evolve", "--out", out, "--resume"])
    v2 = correct(r2, lambda: None if len((out / "generations.jsonl").read_text().splitlines()) == 8 else
                 "the resumed run does not hold 8 generations")
    return Verdict(v2.cls, f"{v.detail}; --resume finished it" if v2.cls == "correct" else v2.detail)


def _read_only(lab: Lab, argv_of: Callable[[Path], list]) -> Verdict:
    ro = lab.tmpfs("ro", 256, read_only=True)
    if ro is not None:
        return refused(lab.cli(argv_of(ro)), "Read-only file system")
    ro = lab.path("ro_sim")
    ro.mkdir()
    with simulated_read_only(ro):
        v = refused(lab.cli(argv_of(ro)), "Read-only file system")
    return Verdict(v.cls, v.detail + " (simulated)")


def a_ro_evolve(lab):
    return _read_only(lab, lambda ro: ["evolve", "--out", ro / "run", *RUN])


def a_ro_reproduce(lab):
    return _read_only(lab, lambda ro: ["reproduce", "--scale", "quick", "--out", ro / "study"])


def a_ro_render(lab):
    return _read_only(lab, lambda ro: ["render", S1 / "base" / "traces.npz", "--trace", "adapt_in_evo", "--out", ro / "v.mp4"])


def a_ro_compare(lab):
    return _read_only(lab, lambda ro: ["compare", S1, S5, "--out", ro / "cmp"])


def a_ro_bench(lab):
    return _read_only(lab, lambda ro: ["bench", "--batches", "1", "--out", ro / "b.json"])


def a_ro_evaluate(lab):
    run = lab.run_folder()
    return _read_only(lab, lambda ro: ["evaluate", run, "--json", ro / "e.json"])


def a_render_seconds_nan(lab):
    return refused(lab.cli(["render", lab.run_folder(), "--seconds", "nan", "--out", lab.path("v.gif")]),
                   r"--seconds: must lie in \(0, 3600\]")


def a_render_seconds_huge(lab):
    return refused(lab.cli(["render", lab.run_folder(), "--seconds", "1e9", "--out", lab.path("v.gif")]),
                   r"--seconds: must lie in \(0, 3600\]")


def a_duration_huge(lab):
    return refused(lab.cli(["evolve", "rollout.duration=1e8", "--out", lab.path("x")]), r"rollout.duration: must lie in")


def a_bench_threads(lab):
    r = lab.cli(["bench", "--native-threads", "-3", "--out", lab.path("b.json")])
    v = refused(r, "--native-threads: must be >= 1")
    return v if v.cls != "clear-error" or r.seconds < 30 else Verdict("silent-wrong", f"refused after {r.seconds:.0f} s")


def a_compare_truncated(lab):
    a, b = lab.compare_copy(S1, "ca"), lab.compare_copy(S5, "cb")
    grid = a / "grid" / "table.csv"
    text = grid.read_text()
    grid.write_text(text[: len(text) // 2])
    return refused(lab.cli(["compare", a, b, "--out", lab.path("cmp")]), "table .*grid/table.csv: cut off")


def a_compare_cut_at_line(lab):
    a, b = lab.compare_copy(S1, "ca"), lab.compare_copy(S5, "cb")
    grid = a / "grid" / "table.csv"
    grid.write_text("".join(grid.read_text().splitlines(keepends=True)[:-30]))
    return refused(lab.cli(["compare", a, b, "--out", lab.path("cmp")]), "holds 870 rows, but its test has 900")


def _nan_cell(path: Path, row: int, column: str = "distance") -> None:
    lines = path.read_text().splitlines(keepends=True)
    cells = lines[row].rstrip("\n").split(",")
    cells[lines[0].rstrip("\n").split(",").index(column)] = "nan"
    lines[row] = ",".join(cells) + "\n"
    path.write_text("".join(lines))


def a_redo_stats_nan(lab):
    study = lab.tiny_study()
    _nan_cell(study / "grid" / "table.csv", 4)
    before = snapshot(study / "stats")
    return refused(lab.cli(["reproduce", "--out", study, "--redo", "stats"]), "row 4 has distance = nan", before)


def a_fault_env(lab):
    return refused(lab.cli(["evolve", "--out", lab.path("x"), *RUN], env={files.FAULT_ENV: "checkpoint:partial@x"}),
                   "MJX_FABLE_FAULT: expected")


def a_duplicate_yaml(lab):
    f = lab.path("dup.yaml")
    f.write_text("evolve: {population: 8}\nrollout: {duration: 0.2}\nevolve: {generations: 2}\n")
    return refused(lab.cli(["evolve", "--config", f, "--out", lab.path("x")]), "duplicate key 'evolve'")


def a_alias_bomb(lab):
    f = lab.path("bomb.yaml")
    f.write_text("a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{n}: &{n} [{', '.join(['*' + p] * 9)}]\n" for p, n in zip("abcdefgh", "bcdefghi")))
    r = lab.cli(["evolve", "--config", f, "--out", lab.path("x")])
    v = refused(r, "expands to .* values")
    return v if v.cls != "clear-error" or r.seconds < 10 else Verdict("silent-wrong", f"took {r.seconds:.0f} s")


def a_genome_true(lab):
    run = lab.run_folder()
    doc = json.loads((run / "best_genome.json").read_text())
    doc["runs"][0]["params"]["omega"] = True
    (run / "best_genome.json").write_text(json.dumps(doc))
    return refused(lab.cli(["evaluate", run]), "omega = True is not a number")


def a_max_rfs(lab):
    return refused(lab.cli(["evolve", "rollout.controller=pid+cerebellum", "evolve.evolve_pid=false",
                            "cerebellum.max_rfs=100000000", *RUN[1:], "--out", lab.path("x")]),
                   "^mjx-fable evolve: error: cerebellum.max_rfs: .*lower cerebellum.max_rfs")


def a_threads_env(lab):
    return refused(lab.cli(["evolve", "--out", lab.path("x"), *RUN], env={"MJX_FABLE_NATIVE_THREADS": "abc"}),
                   "MJX_FABLE_NATIVE_THREADS: expected an integer")


def a_max_batch_env(lab):
    return refused(lab.cli(["evolve", "--out", lab.path("x"), *RUN], env={"MJX_FABLE_NATIVE_MAX_BATCH": "abc"}),
                   "MJX_FABLE_NATIVE_MAX_BATCH: expected an integer")


def a_out_empty(lab):
    v = refused(lab.cli(["evolve", "--out", "", *RUN]), "an empty path")
    written = sorted(p.name for p in Path.cwd().iterdir())
    return Verdict("silent-wrong", f"wrote {written} into the current folder") if written else v


def _foreign(lab, overrides) -> Verdict:
    run = lab.run_folder()
    other = lab.path("other")
    assert lab.cli(["evolve", "--out", other, *RUN, *overrides]).rc == 0
    for name in ("checkpoint.npz", "checkpoint.prev.npz"):
        shutil.copy(other / name, run / name)
    before = snapshot(run)
    return refused(lab.cli(["evolve", "--out", run, "--resume", "evolve.generations=3"]), "belongs to another run", before)


def a_foreign_seed(lab):
    return _foreign(lab, ["evolve.seed=1"])


def a_foreign_config(lab):
    return _foreign(lab, ["variants.friction=[0.5]"])


def _edited(lab, old, new) -> Verdict:
    run = lab.run_folder()
    (run / "config.yaml").write_text((run / "config.yaml").read_text().replace(old, new))
    before = snapshot(run)
    return refused(lab.cli(["evolve", "--out", run, "--resume", "evolve.generations=3"]), "belongs to another run", before)


def a_edited_population(lab):
    return _edited(lab, "population: 4", "population: 6")


def a_edited_duration(lab):
    return _edited(lab, "duration: 0.2", "duration: 0.4")


def a_deleted_individuals(lab):
    run = lab.run_folder()
    (run / "individuals.jsonl").unlink()
    before = snapshot(run)
    return refused(lab.cli(["evolve", "--out", run, "--resume", "evolve.generations=3"]), "individuals.jsonl: missing",
                   before)


def a_deleted_best_genome(lab):
    run = lab.run_folder()
    good = (run / "best_genome.json").read_bytes()
    (run / "best_genome.json").unlink()
    r = lab.cli(["evolve", "--out", run, "--resume"])
    return correct(r, lambda: None if (run / "best_genome.json").is_file() and (run / "best_genome.json").read_bytes()
                   == good else "best_genome.json not restored as it was")


def a_resume_finished(lab):
    run = lab.run_folder()
    before = snapshot(run)
    r = lab.cli(["evolve", "--out", run, "--resume"])
    return correct(r, lambda: None if "nothing to do" in r.err and "wrote" not in r.err and "0/2" not in r.err else
                   f"status lines: {r.err.strip().splitlines()[-3:]}", before)


def a_evolve_study_evolution(lab):
    study = lab.tiny_study()
    before = snapshot(study)
    return refused(lab.cli(["evolve", "--out", study / "evolution", "--resume", "evolve.generations=4"]),
                   "lies inside the study", before)


HOLDER = """
import sys
from mjx_fable import files
with files.folder_lock(sys.argv[1], "mjx-fable reproduce (a running study)"):
    print("locked", flush=True)
    sys.stdin.read()
"""


def a_evolve_inside_running_study(lab):
    outer = lab.path("running")
    outer.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(outer)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        holder.stdout.readline()
        return refused(lab.cli(["evolve", "--out", outer / "evolution" / "x", *RUN]), "lies inside .* another mjx-fable")
    finally:
        holder.kill()
        holder.wait()


def a_reproduce_compare_folder(lab):
    out = lab.path("cmp")
    assert lab.cli(["compare", S1, S5, "--out", out]).rc == 0
    before = snapshot(out)
    return refused(lab.cli(["reproduce", "--scale", "quick", "--out", out]), "holds compare.json but no study.yaml", before)


def a_redo_evolve(lab):
    study = lab.tiny_study()
    old = snapshot(study / "evolution")
    r = lab.cli(["reproduce", "--out", study, "--redo", "evolve", "--until", "evolve"])

    def check():
        kept = [p for p in study.iterdir() if p.name.startswith("evolution.before-redo-")]
        if len(kept) != 1 or {k.replace(str(kept[0]), str(study / "evolution")): v for k, v in snapshot(kept[0]).items()} != old:
            return "the previous evolution was not kept as it was"
        return None if (study / "evolution" / "checkpoint.npz").is_file() else "no new evolution"

    return correct(r, check)


def a_csv_without_experiment(lab):
    return refused(lab.cli(["evaluate", lab.run_folder(), "--csv", lab.path("t.csv")]), "--csv: writes the per-rollout")


def a_json_with_experiment(lab):
    return refused(lab.cli(["evaluate", lab.run_folder(), "--experiment", "base", "--json", lab.path("t.json")]),
                   "--json: not with --experiment")


def a_compare_pipe_label(lab):
    out = lab.path("cmp")
    r = lab.cli(["compare", f"{S1}=a|b", f"{S5}=c", "--out", out])

    def check():
        md = (out / "compare.md").read_text()
        rows = [ln for ln in md.split("## Distance per test")[1].split("## Falls")[0].splitlines() if ln.startswith("| a")]
        ok = len(rows) == 2 and all(ln.replace("\\|", "").count("|") == 10 for ln in rows)
        return None if ok else f"compare.md rows broken: {rows}"

    return correct(r, check)


def a_compare_nan(lab):
    a, b = lab.compare_copy(S1, "ca"), lab.compare_copy(S5, "cb")
    _nan_cell(a / "base" / "table.csv", 3)
    return refused(lab.cli(["compare", a, b, "--out", lab.path("cmp")]), "row 3 has distance = nan")


def a_render_huge_size(lab):
    r = lab.cli(["render", lab.run_folder(), "--size", "100000x100000", "--out", lab.path("v.mp4")])
    v = refused(r, "--size: width and height must be even and lie in")
    return v if v.cls != "clear-error" or r.seconds < 10 else Verdict("silent-wrong", f"refused after {r.seconds:.0f} s")


def a_render_damping_nan(lab):
    log = Path.cwd() / "MUJOCO_LOG.TXT"
    had = log.exists()
    v = refused(lab.cli(["render", lab.run_folder(), "--damping", "nan", "--out", lab.path("v.gif")]), "--damping: must lie")
    return Verdict("silent-wrong", "MUJOCO_LOG.TXT left behind") if log.exists() and not had else v


def a_render_damping_huge(lab):
    return refused(lab.cli(["render", lab.run_folder(), "--damping", "1e9", "--out", lab.path("v.gif")]), "--damping: must lie")


def a_best_genome_generation(lab):
    run = lab.run_folder()
    doc = json.loads((run / "best_genome.json").read_text())
    rows = [json.loads(x) for x in (run / "individuals.jsonl").read_text().splitlines()]
    best = doc["runs"][0]
    scored = [r["generation"] for r in rows if best["distance_m"] in r["distance"][0]]
    ok = scored and best.get("generation") == scored[0] and doc.get("generations_done") == 2
    return Verdict("correct", f"scored in generation {scored[0]}") if ok else \
        Verdict("silent-wrong", f"generation {best.get('generation')}, scored in {scored}")


def _fast(argv) -> Callable[[Lab], Verdict]:
    def attack(lab):
        best = min((lab.process(argv, timeout=60) for _ in range(3)), key=lambda r: r.seconds)
        if (why := _escaped(best)) is not None:
            return Verdict("traceback", why)
        if best.seconds > 1.5:
            return Verdict("silent-wrong", f"{best.seconds:.2f} s (more than 1.5 s)")
        return Verdict("correct" if best.rc == 0 else "clear-error", f"{best.seconds:.2f} s (best of 3), exit {best.rc}")

    return attack


def a_compare_prints(lab):
    r = lab.cli(["compare", f"{S1}=A", f"{S5}=B", "--out", lab.path("cmp")])
    return correct(r, lambda: None if "A: adapt_in_evo" in r.out and "distance per test" in r.out else "no table printed")


def a_generation_progress(lab):
    lab.run_folder()
    err = lab.cache["run_err"]
    ok = "generation 0: evaluating 4 rollouts" in err and err.index("generation 0: evaluating") < err.index("gen   0")
    return Verdict("correct", "a line before the first generation") if ok else Verdict("silent-wrong", "no line before gen 0")


def a_json_dir(lab):
    run, folder = lab.run_folder(), lab.path("adir")
    folder.mkdir()
    r = lab.cli(["evaluate", run, "--json", folder])
    v = refused(r, "is a folder")
    return v if v.cls != "clear-error" or r.seconds < 10 else Verdict("silent-wrong", f"refused after {r.seconds:.0f} s")


def a_until_report(lab):
    study = lab.path("until")
    r = lab.cli(["reproduce", "--scale", "quick", "--out", study, "--until", "select", *TINY])
    return correct(r, lambda: None if "report in" not in r.err and "not run yet" in r.err else
                   f"closing line: {r.err.strip().splitlines()[-1]}")


def a_continued_study(lab):
    study = lab.tiny_study()
    stages = json.loads((study / "stages.json").read_text())
    for s in ("stats", "figures", "videos", "report"):
        stages.pop(s)
    (study / "stages.json").write_text(json.dumps(stages))
    r = lab.cli(["reproduce", "--out", study])
    wrote = [ln for ln in r.err.splitlines() if ln.startswith("wrote ")]
    want = [f"wrote {study}/{x}" for x in ("stages.json", "stats/", "figures/", "videos/", "report.md")]
    return correct(r, lambda: None if wrote == want else f"wrote lines {wrote}")


def a_internal_names_sweep(lab):
    f = lab.path("two.yaml")
    f.write_text("name: two\nevolve: {generations: 2}\narms:\n  a: {}\n  b: {}\n")
    r = lab.cli(["evaluate", lab.run_folder(), "--config", f])
    v = refused(r, "is a sweep .* this command takes one run's config")
    return Verdict("silent-wrong", "names load_sweep") if "load_sweep" in r.err else v


def a_internal_names_quick(lab):
    r = lab.cli(["reproduce", "--config", ROOT / "configs" / "quick.yaml", "--out", lab.path("s")])
    v = refused(r, "is not a study")
    return Verdict("silent-wrong", "names internals") if "got None" in r.err else v


def a_experiment_scale_quick(lab):
    r = lab.cli(["evaluate", lab.run_folder(), "--experiment", "dynamic", "--scale", "quick", "study.dynamic_repeats=1",
                 "study.dynamic_duration=1", "--csv", lab.path("d.csv")])
    return correct(r, lambda: None if "dynamic test with the cerebellum, 1 rollouts x 1 s" in r.err else
                   "not the quick sizes")


def a_dynamic_one_key(lab):
    from mjx_fable import study_config

    s = study_config.load_tests(["study.dynamic_duration=6"])
    ok = s.dynamic_window == (2.5, 6.0) and [t for t, _ in s.dynamic_schedule] == [0.0, 2.5, 5.0]
    return Verdict("correct", "window (2.5, 6) and switches at 2.5, 5 s") if ok else \
        Verdict("silent-wrong", f"{s.dynamic_window} {s.dynamic_schedule}")


ATTACKS = [
    Attack("Data lost", "compare --out over another comparison, without --force", a_compare_over_comparison),
    Attack("Data lost", "reproduce --redo figures on a full disk", a_redo_figures_full_disk),
    Attack("Data lost", "reproduce --redo videos on a full disk (ffmpeg fails)", a_redo_videos_full_disk),
    Attack("Data lost", "render --out x.mp4 over a good video on a full disk", a_render_over_video_full_disk),
    Attack("Data lost", "a checkpoint of a newer format + --resume (a .prev beside it)", a_newer_checkpoint),
    Attack("Tracebacks", "deeply nested YAML config", a_deep_yaml),
    Attack("Tracebacks", "deeply nested override", a_deep_override),
    Attack("Tracebacks", "deeply nested genome JSON", a_deep_genome),
    Attack("Tracebacks", "Ctrl-C (a real SIGINT) in evolve, then --resume", a_ctrl_c),
    Attack("Tracebacks", "read-only --out: evolve", a_ro_evolve),
    Attack("Tracebacks", "read-only --out: reproduce", a_ro_reproduce),
    Attack("Tracebacks", "read-only --out: render", a_ro_render),
    Attack("Tracebacks", "read-only --out: compare", a_ro_compare),
    Attack("Tracebacks", "read-only --out: bench", a_ro_bench),
    Attack("Tracebacks", "read-only --out: evaluate --json", a_ro_evaluate),
    Attack("Tracebacks", "render --seconds nan", a_render_seconds_nan),
    Attack("Tracebacks", "render --seconds 1e9", a_render_seconds_huge),
    Attack("Tracebacks", "rollout.duration=1e8", a_duration_huge),
    Attack("Tracebacks", "bench --native-threads -3", a_bench_threads),
    Attack("Tracebacks", "compare on a truncated grid/table.csv", a_compare_truncated),
    Attack("Tracebacks", "compare on a grid/table.csv cut at a line's end", a_compare_cut_at_line),
    Attack("Tracebacks", "reproduce --redo stats with a NaN in a table", a_redo_stats_nan),
    Attack("Tracebacks", "a malformed MJX_FABLE_FAULT", a_fault_env),
    Attack("Silent wrong: config", "a duplicate YAML section", a_duplicate_yaml),
    Attack("Silent wrong: config", "a YAML alias bomb", a_alias_bomb),
    Attack("Silent wrong: config", '"omega": true in a genome', a_genome_true),
    Attack("Silent wrong: config", "cerebellum.max_rfs=100000000 (the memory message names it)", a_max_rfs),
    Attack("Silent wrong: config", "MJX_FABLE_NATIVE_THREADS=abc", a_threads_env),
    Attack("Silent wrong: config", "MJX_FABLE_NATIVE_MAX_BATCH=abc", a_max_batch_env),
    Attack("Silent wrong: config", "--out ''", a_out_empty),
    Attack("Silent wrong: resume", "a checkpoint of another run (other seed)", a_foreign_seed),
    Attack("Silent wrong: resume", "a checkpoint of another run (other config)", a_foreign_config),
    Attack("Silent wrong: resume", "an edited config.yaml (population)", a_edited_population),
    Attack("Silent wrong: resume", "an edited config.yaml (duration)", a_edited_duration),
    Attack("Silent wrong: resume", "a deleted individuals.jsonl", a_deleted_individuals),
    Attack("Silent wrong: resume", "a deleted best_genome.json (restored)", a_deleted_best_genome),
    Attack("Silent wrong: resume", "--resume on a finished run", a_resume_finished),
    Attack("Silent wrong: studies", "evolve --out STUDY/evolution --resume", a_evolve_study_evolution),
    Attack("Silent wrong: studies", "an evolve inside a running study (the lock covers subfolders)",
           a_evolve_inside_running_study),
    Attack("Silent wrong: studies", "reproduce --out <a compare folder>", a_reproduce_compare_folder),
    Attack("Silent wrong: studies", "--redo evolve reruns the evolution (the old one kept)", a_redo_evolve),
    Attack("Silent wrong: outputs", "evaluate --csv without --experiment", a_csv_without_experiment),
    Attack("Silent wrong: outputs", "evaluate --experiment ... --json", a_json_with_experiment),
    Attack("Silent wrong: outputs", "compare labels with |", a_compare_pipe_label),
    Attack("Silent wrong: outputs", "a NaN distance in a compared table", a_compare_nan),
    Attack("Silent wrong: outputs", "render --size 100000x100000 (before the rollout)", a_render_huge_size),
    Attack("Silent wrong: outputs", "render --damping nan", a_render_damping_nan),
    Attack("Silent wrong: outputs", "render --damping 1e9", a_render_damping_huge),
    Attack("Silent wrong: outputs", "best_genome.json's generation is the one that scored", a_best_genome_generation),
    Attack("New user", "--help within 1.5 s", _fast(["--help"])),
    Attack("New user", "evolve --help within 1.5 s", _fast(["evolve", "--help"])),
    Attack("New user", "a typo'd command within 1.5 s", _fast(["evolv"])),
    Attack("New user", "an unknown option within 1.5 s", _fast(["evolve", "--bogus"])),
    Attack("New user", "compare prints its table", a_compare_prints),
    Attack("New user", "a line before a long generation", a_generation_progress),
    Attack("New user", "evaluate --json DIR checked before the work", a_json_dir),
    Attack("New user", "--until names no report that does not exist", a_until_report),
    Attack("New user", "a continued study lists what it wrote", a_continued_study),
    Attack("New user", "evaluate --config a sweep: no internals named", a_internal_names_sweep),
    Attack("New user", "reproduce --config configs/quick.yaml: no internals named", a_internal_names_quick),
    Attack("New user", "evaluate --experiment --scale quick", a_experiment_scale_quick),
    Attack("New user", "the dynamic test shrunk with one key", a_dynamic_one_key),
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default=None, help="run the attacks whose name holds this text")
    p.add_argument("--keep", default=None, help="work in this folder and keep it (default: a temporary one)")
    args = p.parse_args(argv)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mjx_fable_attacks_"))
    work.mkdir(parents=True, exist_ok=True)
    lab = Lab(work)
    counts = dict.fromkeys(CLASSES, 0)
    t0 = time.perf_counter()
    cwd = Path.cwd()
    (work / "cwd").mkdir(exist_ok=True)
    os.chdir(work / "cwd")  # (an attack that writes into "the current folder" writes here: it stays empty)
    try:
        section = None
        for attack in ATTACKS:
            if args.only and args.only not in attack.name:
                continue
            if attack.section != section:
                section = attack.section
                print(f"\n{section}", flush=True)
            try:
                verdict = attack.run(lab)
            except Exception as e:  # noqa: BLE001 - the attack's own set-up failed: count it, never hide it
                verdict = Verdict("traceback", f"(in the attack's set-up) {type(e).__name__}: {e}")
            counts[verdict.cls] += 1
            print(f"  {verdict.cls:<12s} {attack.name}" + (f" — {verdict.detail}" if verdict.detail else ""), flush=True)
    finally:
        os.chdir(cwd)
        lab.unmount()
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    total = sum(counts.values())
    print(f"\n{total} attacks in {time.perf_counter() - t0:.0f} s: " + ", ".join(f"{counts[c]} {c}" for c in CLASSES))
    return 1 if any(counts[c] for c in BAD) else 0


if __name__ == "__main__":
    sys.exit(main())
