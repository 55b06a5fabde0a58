"""Same seed, same bits: run a fixed set of commands with one source tree and compare what they wrote
with what another tree (or a saved folder) wrote, file by file.

Written for refactors that must not change a result (issue 19's "pure moves"): record the outputs of the
code before the change, then check the code after it against them, on the same machine and CPU.

    python scripts/check_identical.py run --tree /tmp/ref_src --out /tmp/ref_outputs    # before
    python scripts/check_identical.py run --tree . --out /tmp/new_outputs               # after
    python scripts/check_identical.py compare /tmp/ref_outputs /tmp/new_outputs

`run` calls the command line (`python -m mjx_fable.cli`, the tree on PYTHONPATH, JAX on the CPU) for:

* evolve: configs/quick.yaml with 2 generations (native physics, the `pid` controller);
* evolve_mjx: the MJX backend with the cerebellum learning in the loop and the Gazebo actuator, tiny
  (the feet collide alone: MJX compiles the SDF's 13 hulls for minutes on a CPU, and this command checks
  the rollout's and the loop's plumbing, not the contact);
* evaluate: the first run's genome on 2 robots x 2 frictions x 2 repeats with encoder noise, as JSON;
* reproduce: the whole study at quick scale with tests/study/test_reproduce.py's TINY sizes.

`compare` reads every file under both folders: JSON and JSON-lines with the wall-clock, machine and
cache fields removed, `.npz` archives array by array (bits), CSV / YAML / Markdown as text with the
wall times and dates of report.md's stage table blanked, and images and videos skipped (their encoders stamp them; the
arrays they draw are compared through the CSV beside each figure and the traces). It prints one line
per differing file and exits 1 if any differ.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

def _tiny() -> list[str]:
    """tests/study/test_reproduce.py's TINY (one source): every stage of the study in a few minutes."""
    path = Path(__file__).resolve().parents[1] / "tests" / "study" / "test_reproduce.py"
    spec = importlib.util.spec_from_file_location("_test_reproduce", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return list(mod.TINY)


TINY = _tiny()


def commands(tree: Path, out: Path) -> list[tuple[str, list[str]]]:
    """(name, argv after `mjx-fable`) of every recorded command."""
    quick = str(tree / "configs" / "quick.yaml")
    return [
        ("evolve", ["evolve", "--config", quick, "evolve.generations=2", "--out", str(out / "evolve")]),
        ("evolve_mjx", ["evolve", "robot.backend=mjx", "rollout.controller=pid+cerebellum", "evolve.evolve_pid=false",
                        "robot.actuator=gazebo_effort", "robot.collision=feet", "cerebellum.max_rfs=8", "rollout.duration=0.4",
                        "evolve.generations=2", "evolve.population=4", "variants.friction=[0.5,1.0]",
                        "--out", str(out / "evolve_mjx")]),
        ("evaluate", ["evaluate", str(out / "evolve"), "--damping", "0.1,0.2", "--noise", "0.05",
                      "--friction", "0.5,1.0", "--repeats", "2", "--json", str(out / "evaluate.json")]),
        ("reproduce", ["reproduce", "--scale", "quick", "--out", str(out / "reproduce"), *TINY]),
    ]


def run(tree: Path, out: Path, only: list[str]) -> None:
    tree, out = tree.resolve(), out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, PYTHONPATH=str(tree), JAX_PLATFORMS="cpu")
    for name, argv in commands(tree, out):
        if only and name not in only:
            continue
        t0 = time.perf_counter()
        with open(out / f"{name}.log", "w") as log:
            rc = subprocess.call([sys.executable, "-m", "mjx_fable.cli", *argv], cwd=tree, env=env,
                                 stdout=log, stderr=subprocess.STDOUT)
        print(f"{name}: exit {rc} in {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            sys.exit(f"{name} failed: see {out / (name + '.log')}")


# Fields that hold wall-clock times, the machine or the compilation cache, not results.
VOLATILE_KEYS = {"wall_s", "time_s", "elapsed_s", "machine", "created", "started", "finished", "cache",
                 "compile_s", "seconds_per_generation", "date", "host"}
# Substrings of text files that carry a wall time or a date (report.md's stage table), not results.
VOLATILE_TEXT = (
    (re.compile(r"\d{4}-\d{2}-\d{2} \d{2}:\d{2}:\d{2}"), "<date>"),
    (re.compile(r"^(\| [a-z]+ \| )\d+(\.\d+)?( \|)", re.MULTILINE), r"\1<s>\3"),
    (re.compile(r"\*\*total\*\* \| \*\*\d+(\.\d+)?\*\*"), "**total** | <s>"),
    (re.compile(r"\b\d+(\.\d+)? s\b(?= wall| elapsed)|done in \d+(\.\d+)? s"), "<s>"),
)
SKIP_SUFFIXES = {".png", ".mp4", ".gif", ".log", ".pdf", ".svg"}


def _scrub(x):
    if isinstance(x, dict):
        return {k: _scrub(v) for k, v in x.items() if k not in VOLATILE_KEYS}
    if isinstance(x, list):
        return [_scrub(v) for v in x]
    return x


def _scrub_text(text: str) -> str:
    for pattern, repl in VOLATILE_TEXT:
        text = pattern.sub(repl, text)
    return text


def _text(path: Path, root: Path) -> str:
    """A file's text with its output folder written as <out> (paths in logs, genomes, reports)."""
    return path.read_text().replace(str(root), "<out>")


def _same(a: Path, b: Path, roots: tuple[Path, Path]) -> str | None:
    """None if the files agree (as described in the module docstring), else why not."""
    if a.suffix == ".npz":
        with np.load(a) as x, np.load(b) as y:
            if sorted(x.files) != sorted(y.files):
                return f"arrays {sorted(set(x.files) ^ set(y.files))}"
            for k in x.files:
                if x[k].dtype != y[k].dtype or x[k].shape != y[k].shape or x[k].tobytes() != y[k].tobytes():
                    return f"array {k}"
        return None
    if a.suffix in (".json", ".jsonl"):
        ta, tb = _text(a, roots[0]), _text(b, roots[1])
        lines = [ta.splitlines(), tb.splitlines()] if a.suffix == ".jsonl" else [[ta], [tb]]
        if len(lines[0]) != len(lines[1]):
            return f"{len(lines[0])} vs {len(lines[1])} lines"
        for i, (u, v) in enumerate(zip(*lines)):
            if _scrub(json.loads(u)) != _scrub(json.loads(v)):
                return f"record {i}"
        return None
    ta, tb = (_scrub_text(_text(p, r)).splitlines() for p, r in zip((a, b), roots))
    if ta != tb:
        i = next((i for i, (u, v) in enumerate(zip(ta, tb)) if u != v), min(len(ta), len(tb)))
        return f"line {i + 1}: {ta[i] if i < len(ta) else '<end>'!r} vs {tb[i] if i < len(tb) else '<end>'!r}"
    return None


def compare(ref: Path, new: Path) -> int:
    files_ref = {p.relative_to(ref) for p in ref.rglob("*") if p.is_file()}
    files_new = {p.relative_to(new) for p in new.rglob("*") if p.is_file()}
    bad = 0
    for rel in sorted(files_ref ^ files_new):
        print(f"only in {'reference' if rel in files_ref else 'new'}: {rel}")
        bad += 1
    n = 0
    for rel in sorted(files_ref & files_new):
        if rel.suffix in SKIP_SUFFIXES:
            continue
        n += 1
        why = _same(ref / rel, new / rel, (ref.resolve(), new.resolve()))
        if why:
            print(f"differs: {rel}: {why}")
            bad += 1
    print(f"{n} files compared, {bad} difference{'s' if bad != 1 else ''}")
    return 1 if bad else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the recorded commands with one source tree")
    r.add_argument("--tree", type=Path, default=Path(__file__).resolve().parents[1])
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--only", default="", help="comma-separated command names (default: all)")
    c = sub.add_parser("compare", help="compare two output folders")
    c.add_argument("reference", type=Path)
    c.add_argument("new", type=Path)
    args = p.parse_args()
    if args.cmd == "run":
        run(args.tree, args.out, [s for s in args.only.split(",") if s])
        return 0
    return compare(args.reference, args.new)


if __name__ == "__main__":
    sys.exit(main())
