"""`mjx-fable bench --part controller`: PID + cerebellum against PID alone per control step.

For each batch size B, in one process and on the config's physics (``robot.backend``, default auto):
the rollout of a first CMA-ES generation (`throughput.rollout_args`: the initial genome perturbed by
N(0, sigma_init^2)) with ``rollout.controller=pid`` and with ``pid+cerebellum``, every
other setting the same. Both programs are compiled and run once first, then timed alternately
(pid, cerebellum, pid, ...) so that a slow moment of a shared machine falls on both; the ratio is the
cerebellum's median over PID's median. Process CPU seconds are recorded beside the wall (on a CPU
machine shared with other work the CPU-time ratio is the steadier of the two; on a GPU only the wall
means anything). ``n_rfs_max``: the most receptive fields any leg of the batch grew, so the cerebellum's
load is on record beside its cost.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from mjx_fable import files
from mjx_fable.bench import common, throughput
from mjx_fable.physics import native

CONTROLLERS = ("pid", "pid+cerebellum")


def _program(s: common.Setup, batch: int, seed: int):
    """(compiled evaluation, its arguments, compile facts and the warm-up's counts) of one controller."""
    compiled, args, t_lower, t_compile = throughput.prepare_rollout(s, batch, seed)
    t0 = time.perf_counter()
    metrics, _ = jax.block_until_ready(compiled(*args))
    return compiled, args, {"trace_lower_s": t_lower, "compile_s": t_compile,
                            "first_call_s": time.perf_counter() - t0,
                            "n_rfs_max": int(np.max(np.asarray(metrics.n_rfs_max))),
                            "fallen": int(np.sum(np.asarray(metrics.fallen))),
                            "invalid": int(np.sum(np.asarray(metrics.invalid)))}


def bench_pair(steps: int, batch: int, repeats: int, overrides, seed: int) -> dict:
    """Both controllers at one batch size, timed alternately; the row of the table."""
    progs = {}
    for ctrl in CONTROLLERS:
        s = common.make_setup(steps, list(overrides) + [f"rollout.controller={ctrl}"])
        progs[ctrl] = _program(s, batch, seed)
    walls = {c: [] for c in CONTROLLERS}
    cpus = {c: [] for c in CONTROLLERS}
    for _ in range(repeats):
        for ctrl, (compiled, args, _) in progs.items():
            w0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(compiled(*args))
            walls[ctrl].append(time.perf_counter() - w0)
            cpus[ctrl].append(time.process_time() - c0)
    row = {"batch": batch, "steps": steps, "physics": s.problem.spec.backend}
    for ctrl, (_, _, info) in progs.items():
        wall, cpu = common.median(walls[ctrl]), common.median(cpus[ctrl])
        row[ctrl] = dict(info, wall_s=wall, wall_samples_s=walls[ctrl], cpu_s=cpu, cpu_samples_s=cpus[ctrl],
                         ms_per_control_step=1e3 * wall / steps, cpu_ms_per_control_step=1e3 * cpu / steps)
    row["ratio_wall"] = row["pid+cerebellum"]["wall_s"] / row["pid"]["wall_s"]
    row["ratio_cpu"] = row["pid+cerebellum"]["cpu_s"] / row["pid"]["cpu_s"]
    return row


def run_controller(out: Path, steps: int, batches: list[int], repeats: int, overrides, seed: int, console) -> dict:
    doc = {"schema": common.SCHEMA, "part": "controller", "meta": common.metadata(native.default_threads()),
           "config": {"steps": steps, "batches": batches, "repeats": repeats, "overrides": list(overrides)},
           "results": []}
    for batch in batches:
        t0 = time.perf_counter()
        row = bench_pair(steps, batch, repeats, overrides, seed)
        doc["results"].append(row)
        files.write_json(out, doc)
        console.print(f"  B={batch:<6d} {row['physics']:<7s} pid {row['pid']['ms_per_control_step']:.3f} ms, "
                      f"pid+cerebellum {row['pid+cerebellum']['ms_per_control_step']:.3f} ms per control step: "
                      f"{row['ratio_wall']:.2f}x wall, {row['ratio_cpu']:.2f}x CPU time  ({time.perf_counter() - t0:.0f} s)")
    return doc


def controller_markdown(doc: dict) -> str:
    m = doc.get("meta", {})
    lines = [f"{m.get('device_kind', '?')} ({m.get('jax_backend', '?')}, {m.get('cpu_count', '?')} CPUs), "
             f"{doc['config']['steps']} control steps, median of {doc['config']['repeats']}, "
             f"overrides {doc['config']['overrides'] or 'none'}:", "",
             "| B | physics | pid ms / ctrl step | pid+cerebellum ms / ctrl step | ratio (wall) | ratio (CPU time) | fields (max) |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    for r in doc["results"]:
        pid, cb = r["pid"], r["pid+cerebellum"]
        lines.append(f"| {r['batch']} | {r['physics']} | {pid['ms_per_control_step']:.3f} | {cb['ms_per_control_step']:.3f} | "
                     f"{r['ratio_wall']:.2f}x | {r['ratio_cpu']:.2f}x | {cb['n_rfs_max']} |")
    return "\n".join(lines)
