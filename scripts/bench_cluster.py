"""One process on every core against one process per core (issue 28; docs/cluster.md): real `mjx-fable
evolve` runs without the compilation cache, timed by their own generations.jsonl (wall_s of each
generation after the first, which compiles). Prints a table and writes the JSON after every measurement.

Parts:
- `controller`: PID alone and PID + cerebellum, B rollouts of --seconds each (one run, population B, the
  nominal robot), per control step: what the cerebellum costs over the PID in each mode.
- `study`: the S = 10 study's evolution (configs/paper_both.yaml, evolve.n_runs=10, 120 s),
  --study-generations generations: seconds per generation of both arms in each mode.

Modes "PxT": P processes, each pinned to its own T cores (taskset) with T native threads, joined by
jax.distributed (gloo) when P > 1; the default is 1xN (one process on every core) and Nx1 (one per core).

    python scripts/bench_cluster.py --out benchmarks/cluster_cpu.json                 # both parts
    python scripts/bench_cluster.py --part controller --batches 10,64 --out c.json
    python scripts/bench_cluster.py --part controller --modes 2x1 --out k16.json cerebellum.max_rfs=16
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mjx_fable import files

ROOT = Path(__file__).resolve().parents[1]
CONTROL_PERIOD = 0.02  # s, the default robot's


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_mode(mode: str, args: list[str], out: Path, timeout: float) -> list[float]:
    """Run `mjx-fable evolve --out out args` in `mode` "PxT": P processes of T native threads, each pinned to
    its own T cores (P = 1: one process on them, unpinned; P > 1: joined by jax.distributed over gloo).
    Returns the wall_s of every generation but the first."""
    procs_n, threads = (int(x) for x in mode.split("x"))
    # --no-cache: every mode compiles its programs itself (a process of a cluster that loads them from the
    # persistent cache waited ~1 s once more at its second generation, measured), so generation 1 on is clean.
    base = [sys.executable, "-m", "mjx_fable.cli", "--no-cache", "evolve", "--out", str(out)]
    env = {**os.environ, "MJX_FABLE_NATIVE_THREADS": str(threads)}
    if procs_n == 1:
        subprocess.run([*base, *args], env=env, check=True, timeout=timeout, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
    else:
        port, procs = _port(), []
        for i in reversed(range(procs_n)):  # process 0 last: the others are waiting for it
            cores = f"{i * threads}-{(i + 1) * threads - 1}"
            cmd = ["taskset", "-c", cores, *base, "--coordinator", f"127.0.0.1:{port}", "--num-processes",
                   str(procs_n), "--process-id", str(i), *args]
            procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        codes = [p.wait(timeout) for p in procs]
        if any(codes):
            raise RuntimeError(f"{mode}: exit statuses {codes}")
    logs = [out / "generations.jsonl"] if (out / "generations.jsonl").is_file() else sorted(out.glob("*/generations.jsonl"))
    # A sweep logs per arm; every arm's row of a generation carries the same wall time (one call).
    rows = [json.loads(line) for line in logs[0].read_text().splitlines()]
    return [r["wall_s"] for r in rows[1:]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", default="controller,study", help="controller, study or both (comma-separated)")
    ap.add_argument("--batches", default="10,64", help="controller: rollouts per generation")
    ap.add_argument("--seconds", type=float, default=10.0, help="controller: rollout length, s")
    ap.add_argument("--generations", type=int, default=4, help="controller: generations per run (the first compiles)")
    ap.add_argument("--study-generations", type=int, default=2, help="study: generations per run (the first compiles)")
    ap.add_argument("--modes", default=None, help="PxT,... (P processes x T cores each; default 1xN,Nx1 for N cores)")
    ap.add_argument("--out", type=Path, default=Path("cluster.json"))
    ap.add_argument("overrides", nargs="*", help="config overrides for every run, e.g. cerebellum.max_rfs=16")
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    modes = a.modes.split(",") if a.modes else [f"1x{cores}", f"{cores}x1"]
    bad = [m for m in modes if not (m.count("x") == 1 and all(x.isdigit() and int(x) > 0 for x in m.split("x"))
                                    and int(m.split("x")[0]) * int(m.split("x")[1]) <= cores)]
    if bad:
        sys.exit(f"--modes: {bad}: expected PxT with P * T <= {cores} cores")
    doc = {"machine": {"platform": platform.platform(), "cpus": cores, "python": platform.python_version(),
                       "load_average_1m_at_start": os.getloadavg()[0]},
           "args": {k: str(v) for k, v in vars(a).items()}, "results": []}
    work = Path(tempfile.mkdtemp(prefix="bench_cluster_"))
    if not shutil.which("taskset"):
        sys.exit("bench_cluster: needs taskset (util-linux) to pin one process per core")
    try:
        for part in a.part.split(","):
            if part == "controller":
                cases = [(b, c) for b in map(int, a.batches.split(",")) for c in ("pid", "pid+cerebellum")]
                for b, controller in cases:
                    for mode in modes:
                        args = [f"name=bench_{controller.replace('+', '_')}_{b}", f"rollout.duration={a.seconds}",
                                f"evolve.generations={a.generations}", f"evolve.population={b}", "evolve.n_runs=1",
                                f"rollout.controller={controller}", "robot.backend=native", *a.overrides]
                        t0 = time.perf_counter()
                        walls = run_mode(mode, args, work / f"c_{controller}_{b}_{mode}", 1800)
                        steps = round(a.seconds / CONTROL_PERIOD)
                        row = {"part": "controller", "mode": mode, "batch": b, "controller": controller,
                               "steps": steps, "generation_wall_s": walls,
                               "ms_per_control_step": 1e3 * statistics.median(walls) / steps,
                               "command_wall_s": time.perf_counter() - t0}
                        doc["results"].append(row)
                        print(f"controller B={b:3d} {controller:15s} {mode:4s} {row['ms_per_control_step']:.3f} ms/step",
                              flush=True)
                        files.write_json(a.out, doc, indent=1)  # atomic: a failed write keeps the last
            elif part == "study":
                for mode in modes:
                    args = ["--config", str(ROOT / "configs" / "paper_both.yaml"), "evolve.n_runs=10",
                            f"evolve.generations={a.study_generations}", *a.overrides]
                    t0 = time.perf_counter()
                    walls = run_mode(mode, args, work / f"s_{mode}", 3600)
                    row = {"part": "study", "mode": mode, "generation_wall_s": walls,
                           "s_per_generation": statistics.median(walls), "command_wall_s": time.perf_counter() - t0}
                    doc["results"].append(row)
                    print(f"study evolve (paper_both, S=10) {mode:4s} {row['s_per_generation']:.1f} s/generation", flush=True)
                    files.write_json(a.out, doc, indent=1)  # atomic: a failed write keeps the last
            else:
                sys.exit(f"--part: unknown {part!r} (controller, study)")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    # The cerebellum's cost over the PID alone, per mode and batch (the issue's <= 1.3x).
    by = {(r["mode"], r["batch"], r["controller"]): r["ms_per_control_step"] for r in doc["results"]
          if r["part"] == "controller"}
    for mode in modes:
        for b in sorted({k[1] for k in by}):
            if (mode, b, "pid") in by and (mode, b, "pid+cerebellum") in by:
                ratio = by[(mode, b, "pid+cerebellum")] / by[(mode, b, "pid")]
                doc.setdefault("cerebellum_over_pid", {})[f"{mode} B={b}"] = ratio
                print(f"PID + cerebellum / PID alone, {mode}, B={b}: {ratio:.2f}x")
    files.write_json(a.out, doc, indent=1)  # atomic: a failed write keeps the last


if __name__ == "__main__":
    main()
