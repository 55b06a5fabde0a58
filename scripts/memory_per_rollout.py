"""How many bytes does one rollout need, and how many fit on a card? (issue: performance, "Memory").

For each controller (pid, pid+cerebellum with capacity K for every K in `--ks`) and trace setting (none,
every `--trace-every` control steps), the flat evaluator of the paper's tests (`rollout.make_evaluate_flat`,
`--seconds` of simulated time) is lowered and compiled for two batch sizes B1 < B2 (nothing is run), and
XLA's memory analysis gives the argument, output and temporary bytes of each program. Bytes per rollout =
(total(B2) - total(B1)) / (B2 - B1), so the fixed part (the model, constants) drops out; the largest batch
that fits = (device memory - fixed) / per rollout, against `--card-bytes` (default: the device's
bytes_limit where it reports one, else 80 GB). Also reported: the scan carry per rollout that
memory.MEMORY_PER_CARRY multiplies (memory.rollout_bytes), and the measured ratio. JSON after every measurement.

    python scripts/memory_per_rollout.py --ks 16,128 --out mem.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import mjx_fable  # noqa: F401  (first: the jaxlib 0.10.2 XLA:CPU workaround)

import jax
import numpy as np
from mujoco import mjx

from mjx_fable import config, memory, robot, rollout


def measure(controller: str, k: int, trace_every: int, seconds: float, batches: tuple[int, int]) -> dict:
    over = ["robot.backend=mjx", f"rollout.controller={controller}", f"rollout.duration={seconds}", f"rollout.trace_every={trace_every}",
            "evolve.evolve_pid=false"] + ([f"cerebellum.max_rfs={k}"] if k else [])
    cfg = config.load(None, over)
    m = robot.load_model(cfg.robot)
    spec = rollout.for_call(rollout.make_spec(cfg.robot, cfg.rollout, m, cfg.cerebellum), 1)
    fn = rollout.make_evaluate_flat(spec)
    from mjx_fable import genome
    from mjx_fable import problem as problem_lib

    gspec = genome.genome_spec(evolve_pid=False)
    one = problem_lib.physical_to_params(cfg, gspec, np.asarray(gspec.initial, np.float32))
    totals = {}
    for b in batches:
        params = jax.tree.map(lambda a: np.broadcast_to(a, (b,) + np.shape(a)), one)
        variants = robot.stack_variants([robot.make_variant()] * b)
        keys = jax.random.split(jax.random.key(0), b)
        t0 = time.perf_counter()
        compiled = fn.lower(mjx.put_model(m), variants, params, keys).compile()
        mem = compiled.memory_analysis()
        totals[b] = {"argument": int(mem.argument_size_in_bytes), "output": int(mem.output_size_in_bytes),
                     "temp": int(mem.temp_size_in_bytes), "compile_s": round(time.perf_counter() - t0, 2)}
        totals[b]["total"] = totals[b]["argument"] + totals[b]["output"] + totals[b]["temp"]
    b1, b2 = batches
    per = (totals[b2]["total"] - totals[b1]["total"]) / (b2 - b1)
    fixed = totals[b1]["total"] - per * b1
    carry = memory.carry_bytes(spec)
    return {"controller": controller, "max_rfs": k if controller != "pid" else None, "trace_every": trace_every,
            "seconds": seconds, "batches": list(batches), "programs": {str(b): v for b, v in totals.items()},
            "bytes_per_rollout": per, "fixed_bytes": fixed, "carry_bytes": carry, "per_rollout_over_carry": per / carry}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ks", default="16,128")
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--trace-every", type=int, default=10)
    p.add_argument("--batches", default="64,256")
    p.add_argument("--card-bytes", type=float, default=None)
    p.add_argument("--skip-pid", action="store_true", help="measure the cerebellum rows only")
    p.add_argument("--out", default="mem.json")
    a = p.parse_args()
    dev = jax.devices()[0]
    try:
        limit = (dev.memory_stats() or {}).get("bytes_limit")
    except Exception:
        limit = None
    card = a.card_bytes or limit or 80e9
    batches = tuple(int(b) for b in a.batches.split(","))
    doc = {"device": getattr(dev, "device_kind", str(dev)), "backend": jax.default_backend(), "jax": jax.__version__,
           "platform": platform.platform(), "card_bytes": card, "card_bytes_from": "device" if limit and not a.card_bytes else "assumed",
           "rows": []}
    cases = ([] if a.skip_pid else [("pid", 0)]) + [("pid+cerebellum", int(k)) for k in a.ks.split(",")]
    for controller, k in cases:
        for trace_every in (0, a.trace_every):
            row = measure(controller, k, trace_every, a.seconds, batches)
            row["max_batch_on_card"] = int((card - row["fixed_bytes"]) // row["bytes_per_rollout"])
            doc["rows"].append(row)
            print(f"{controller:15s} K={k or '-':>4} trace={trace_every:2d}: {row['bytes_per_rollout'] / 1e3:9.1f} kB/rollout "
                  f"({row['per_rollout_over_carry']:.2f} x carry), fits {row['max_batch_on_card']:,} on {card / 1e9:.0f} GB", flush=True)
            with open(a.out, "w") as f:
                json.dump(doc, f, indent=2)


if __name__ == "__main__":
    main()
