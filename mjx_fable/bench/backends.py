"""`mjx-fable bench --part backends`: `robot.backend=mjx` against `native` per batch, the same rollout
in the same process, and one real generation of the paper (population 10 x 120 s) on native."""

from __future__ import annotations

import time
from pathlib import Path

from mjx_fable import config as config_lib
from mjx_fable import files
from mjx_fable.bench import common, throughput
from mjx_fable.physics import native


def run_backends(out: Path, steps: int, batches: list[int], repeats: int, overrides: list[str], seed: int,
                 console, paper_generation: bool = True) -> dict:
    """robot.backend=mjx against native per batch (same rollout, same process, same JAX device), and one
    real generation of the paper's protocol (population 10 x 120 s) on the native backend."""
    doc = {"schema": common.SCHEMA, "part": "backends", "meta": common.metadata(0),
           "config": {"steps": steps, "batches": batches, "repeats": repeats, "overrides": overrides,
                      "native_threads": native.default_threads()},
           "results": [], "paper_generation": None}
    setups = {b: common.make_setup(steps, overrides + [f"robot.backend={b}"]) for b in ("mjx", "native")}
    for batch in batches:
        r = {"batch": batch}
        doc["results"].append(r)
        for backend, s in setups.items():
            t0 = time.perf_counter()
            r[backend] = throughput.bench_rollout(s, batch, repeats, seed)
            files.write_json(out, doc)
            console.print(f"  B={batch:<6d} {backend:<7s} {r[backend]['us_per_control_step'] / 1e3:.3f} ms per control "
                          f"step, compile {r[backend]['compile_s']:.1f} s  ({time.perf_counter() - t0:.0f} s)")
        r["native_speedup"] = r["mjx"]["wall_s"] / r["native"]["wall_s"]
        files.write_json(out, doc)
    if paper_generation:
        n = setups["native"].cfg.robot.steps(config_lib.ExperimentConfig().rollout.duration)
        t0 = time.perf_counter()
        doc["paper_generation"] = throughput.bench_generation(n, 10, repeats, overrides + ["robot.backend=native"])
        files.write_json(out, doc)
        console.print(f"  paper generation (10 x 120 s, native): {doc['paper_generation']['wall_s']:.2f} s "
                      f"({time.perf_counter() - t0:.0f} s)")
    return doc


def _ms(part: dict) -> float | None:
    """ms per control step of a timed part, or None if it was not measured."""
    us = part.get("us_per_control_step")
    return None if us is None else us / 1e3


def backends_markdown(doc: dict) -> str:
    lines = ["| B | mjx ms / ctrl step | native ms / ctrl step | native speed-up | mjx compile s | native compile s |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in doc["results"]:
        mj, na = r.get("mjx", {}), r.get("native", {})
        lines.append("| " + " | ".join([
            str(r["batch"]),
            common.fmt(_ms(mj), ".3f"),
            common.fmt(_ms(na), ".3f"),
            common.fmt(r.get("native_speedup"), ".1f") + ("x" if "native_speedup" in r else ""),
            common.fmt(mj.get("compile_s"), ".1f"), common.fmt(na.get("compile_s"), ".1f"),
        ]) + " |")
    g = doc.get("paper_generation")
    if g:
        lines += ["", f"One paper generation (population 10 x 120 s, native): {g['wall_s']:.2f} s measured "
                      f"(compile {g['compile_s']:.1f} s)."]
    return "\n".join(lines)
