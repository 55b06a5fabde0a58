"""`mjx-fable bench --part warm-start`: a cold and a warm start of the persistent compilation cache.

Two fresh Python processes, one after the other, build the same `evolve.make_generation` program with
JAX's persistent cache pointed at one empty folder; the first compiles (cold), the second finds the
executable on disk (warm). Each reports tracing+lowering and compile seconds separately: the cache saves
XLA's compile, not Python's trace.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mjx_fable import files
from mjx_fable.bench import common


_PROBE = """
import json, sys, time
from mjx_fable import cache
cache.enable(sys.argv[1])
t0 = time.perf_counter()
from mjx_fable.bench import common, throughput
t1 = time.perf_counter()
r = throughput.bench_generation(int(sys.argv[2]), int(sys.argv[3]), 1, sys.argv[4:])
r["import_s"] = t1 - t0
r["meta"] = common.metadata(0)
print("PROBE " + json.dumps(r))
"""


def run_warm_start(out: Path, steps: int, population: int, overrides: list[str], console) -> dict:
    # The machine's metadata comes from the probes: this process must not start JAX on a GPU, whose
    # preallocated memory would leave the probes none (seen on an H100: cuSolver could not start).
    doc = {"schema": common.SCHEMA, "part": "warm-start", "meta": None,
           "config": {"steps": steps, "population": population, "overrides": overrides}, "runs": []}
    env = {**os.environ, "MJX_FABLE_NO_CACHE": "", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    with tempfile.TemporaryDirectory(prefix="mjx_fable_cache_") as folder:
        for label in ("cold", "warm"):
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-c", _PROBE, folder, str(steps), str(population), *overrides],
                                 capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t0
            line = next((x for x in res.stdout.splitlines() if x.startswith("PROBE ")), None)
            if res.returncode != 0 or line is None:
                raise RuntimeError(f"warm-start probe ({label}) failed:\n{res.stderr[-2000:]}")
            r = json.loads(line[len("PROBE "):])
            doc["meta"] = doc["meta"] or r.pop("meta")
            r.pop("meta", None)
            r.update(label=label, process_wall_s=wall,
                     cache_files=sum(1 for _ in Path(folder).rglob("*") if _.is_file()))
            doc["runs"].append(r)
            files.write_json(out, doc)
            console.print(f"  {label}: trace+lower {r['trace_lower_s']:.1f} s, compile {r['compile_s']:.2f} s, "
                          f"process {wall:.1f} s")
    return doc


def warm_start_markdown(doc: dict) -> str:
    lines = ["| run | import s | trace + lower s | compile s | first call s | process wall s |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in doc["runs"]:
        lines.append(f"| {r['label']} | {r['import_s']:.1f} | {r['trace_lower_s']:.1f} | {r['compile_s']:.2f} | "
                     f"{r['first_call_s']:.2f} | {r['process_wall_s']:.1f} |")
    return "\n".join(lines)
