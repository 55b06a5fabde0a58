"""How many of a leg's LWPR fields pass the activation gate at each update? The measurement behind
``cerebellum.update_chunk`` (docs/performance.md, "The LWPR update").

Runs one pid+cerebellum rollout of a saved gait (a best_genome.json of an adapt-in-evo run: 14-D
genome, PID at Table 2's gains) on the nominal robot and records, at every LWPR update of every leg,
the number of fields whose activation exceeds the update gate (w > 0.001) and the field count. The
counts leave the jitted program through an unordered `io_callback`, so the rollout is the real one.
Reports percentiles of both and the share of updates above 16 and 32 gated fields.

Usage:

    python scripts/measure_gated_fields.py GENOME.json --duration 120 --out gated.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import mjx_fable  # noqa: F401  (first: sets the jaxlib 0.10.2 XLA:CPU workaround before jax computes)

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback

from mjx_fable import config, files

from mjx_fable import problem as problem_lib
from mjx_fable.control import lwpr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("genome", help="best_genome.json of an adapt-in-evo run (its first run is used)")
    ap.add_argument("--duration", type=float, default=120.0, help="seconds simulated")
    ap.add_argument("--seed", type=int, default=0, help="encoder-noise key")
    ap.add_argument("--out", default="gated_fields.json")
    args = ap.parse_args()

    counts, fields = [], []

    def record(n_gated, n_rfs):
        counts.append(np.asarray(n_gated).reshape(-1))
        fields.append(np.asarray(n_rfs).reshape(-1))

    real = lwpr.update_with_origin

    def counted(cfg, state, x, y, hyper=None):
        xn = lwpr._normalise(cfg, x, state.rfs.c.dtype)
        w, _, _ = lwpr._kernel(cfg, state.rfs, xn)
        n_gated = jnp.sum((jnp.arange(cfg.max_rfs) < state.n_rfs) & (w > lwpr._W_GATE))
        io_callback(record, None, n_gated, state.n_rfs, ordered=False)
        return real(cfg, state, x, y, hyper)

    lwpr.update_with_origin = counted
    cfg = config.load(None, [f"rollout.duration={args.duration}", "rollout.controller=pid+cerebellum",
                             "evolve.evolve_pid=false"])
    problem = problem_lib.build_problem(cfg)
    doc = files.read_json(Path(args.genome), "best genome", keys=("runs",))
    gait = doc["runs"][0]["params"]
    x = np.asarray([[gait[n] for n in problem.gspec.names]], np.float32)
    params = problem_lib.physical_population_to_params(problem, jnp.asarray(x))
    metrics, _ = jax.block_until_ready(problem.evaluate(problem.model, problem.variants, params, jax.random.key(args.seed)))
    c, n = np.concatenate(counts), np.concatenate(fields)
    out = {
        "genome": args.genome, "duration_s": args.duration, "seed": args.seed, "updates": int(c.size),
        "distance_m": float(np.asarray(metrics.distance).reshape(-1)[0]), "max_rfs": cfg.cerebellum.max_rfs,
        "gated_percentiles": {str(q): float(np.percentile(c, q)) for q in (50, 90, 99, 100)},
        "n_rfs_percentiles": {str(q): float(np.percentile(n, q)) for q in (50, 90, 99, 100)},
        "share_gated_over_16": float(np.mean(c > 16)), "share_gated_over_32": float(np.mean(c > 32)),
    }
    files.write_json(Path(args.out), out)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
