"""What does the cerebellum cost inside a control step, against the physics? (issue: the cerebellum in
the rollout, "Capacity and cost").

For each batch size B, in one process on the current JAX backend, the real evaluation
(`rollout.make_evaluate`, P = B individuals x V = 1 nominal robot, the Table 1 initial genome perturbed by
N(0, 0.3^2) in the search space, PID at Table 2's fixed gains) is timed over `--steps` control steps with

* controller `pid` (CPG + PID + 5 MJX physics substeps per 10 ms control step), and
* controller `pid+cerebellum` with capacity K for every K in `--ks` (4 ULMs per robot: predict + update
  of each leg's LWPR and the Purkinje layer, Eqs. 5-10),

and *cerebellum share* = (wall_cb - wall_pid) / wall_cb: the fraction of a control step the cerebellum
adds. Each program is lowered and compiled explicitly, called once to warm up, then timed `--repeats`
times with `block_until_ready`; medians are reported and all samples kept. The JSON is rewritten after
every measurement, so a run cut off by a time limit keeps what it finished. The overflow and the most
fields per leg are recorded as a sanity check: a K that overflows in the timed horizon does the same work
per step as one that does not (every slot is computed either way), so the cost is K's.

    python scripts/bench_cerebellum.py --batches 1,64 --ks 16,32,64,128 --steps 100 --out cb_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import mjx_fable  # noqa: F401  (first: sets the jaxlib 0.10.2 XLA:CPU workaround before jax computes)

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_fable import genome, robot, rollout
from mjx_fable.control import cerebellum


def _machine() -> dict:
    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "host_cpus": os.cpu_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "load_avg_1min": os.getloadavg()[0],
    }


def _population(key: jax.Array, batch: int, rcfg: rollout.RolloutConfig) -> rollout.Params:
    """B perturbed Table 1 genomes (14-D, PID fixed at Table 2's gains), CMA-ES's first generation."""
    gspec = genome.genome_spec(evolve_pid=False)
    z0 = genome.initial_search(gspec)
    z = z0 + 0.3 * jax.random.normal(key, (batch, gspec.size))  # N(z0, 0.3^2 I), as CMA-ES's first ask

    def decode(zi):
        c, p = genome.decode(gspec, genome.to_physical(gspec, zi), fixed_pid=genome.FIXED_PID,
                             coupling=rcfg.coupling, gamma=rcfg.gamma)
        return rollout.Params(cpg=c, pid=p)

    return jax.vmap(decode)(z)


def measure(batch: int, controller: str, k: int, steps: int, repeats: int, seed: int) -> dict:
    rc = robot.RobotConfig(backend="mjx")  # the cerebellum's share of an MJX control step
    m = robot.load_model(rc)
    rcfg = rollout.RolloutConfig(duration=steps * rc.control_period, controller=controller)
    spec = rollout.for_call(rollout.make_spec(rc, rcfg, m, cerebellum.CerebellumConfig(max_rfs=k)), batch)
    variants = robot.grid([0.15], [0.0], [1.0])
    model_b, in_axes = robot.batch_model(mjx.put_model(m), spec.index, variants)
    params = _population(jax.random.key(seed), batch, rcfg)
    evaluate = rollout.make_evaluate(spec, in_axes)
    key = jax.random.key(seed + 1)

    t0 = time.perf_counter()
    lowered = evaluate.lower(model_b, variants, params, key)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    metrics, _ = jax.block_until_ready(compiled(model_b, variants, params, key))  # warm-up
    walls = []
    for _ in range(repeats):
        ts = time.perf_counter()
        jax.block_until_ready(compiled(model_b, variants, params, key))
        walls.append(time.perf_counter() - ts)
    wall = statistics.median(walls)
    return {
        "batch": batch,
        "controller": controller,
        "max_rfs": k if controller != "pid" else None,
        "steps": steps,
        "wall_s": wall,
        "wall_samples_s": walls,
        "ms_per_ctrl_step": 1e3 * wall / steps,
        "phys_steps_per_s": batch * steps * rc.substeps / wall,
        "trace_lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "invalid": int(np.sum(np.asarray(metrics.invalid))),
        "mean_distance_m": float(np.mean(np.asarray(metrics.distance))),
        "n_rfs_max": int(np.max(np.asarray(metrics.n_rfs_max))),
        "overflow_total": int(np.sum(np.asarray(metrics.n_overflow))),
    }


def table(results: list[dict]) -> str:
    pid_wall = {r["batch"]: r["wall_s"] for r in results if r["controller"] == "pid"}
    lines = ["| B | controller | K | ms / ctrl step | phys steps/s | cerebellum share | max RFs/leg | overflow | compile s |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        base = pid_wall.get(r["batch"])
        share = "" if r["controller"] == "pid" or base is None else f"{(r['wall_s'] - base) / r['wall_s']:.0%}"
        lines.append(
            f"| {r['batch']} | {r['controller']} | {r['max_rfs'] or ''} | {r['ms_per_ctrl_step']:.3f} |"
            f" {r['phys_steps_per_s'] / 1e3:.1f} k | {share} | {r['n_rfs_max'] if r['max_rfs'] else ''} |"
            f" {r['overflow_total'] if r['max_rfs'] else ''} | {r['compile_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", default="1,64", help="batch sizes B, comma-separated")
    ap.add_argument("--ks", default="16,32,64", help="cerebellum capacities K, comma-separated")
    ap.add_argument("--steps", type=int, default=100, help="control steps per timed rollout")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_cerebellum.json")
    args = ap.parse_args(argv)
    doc = {"machine": _machine(), "args": vars(args), "results": []}
    for batch in [int(b) for b in args.batches.split(",")]:
        for controller, k in [("pid", 1)] + [("pid+cerebellum", int(k)) for k in args.ks.split(",")]:
            r = measure(batch, controller, k, args.steps, args.repeats, args.seed)
            doc["results"].append(r)
            with open(args.out, "w") as f:
                json.dump(doc, f, indent=2)
            print(f"B={batch} {controller} K={k}: {r['ms_per_ctrl_step']:.3f} ms/ctrl step, "
                  f"compile {r['compile_s']:.1f} s, max RFs {r['n_rfs_max']}, overflow {r['overflow_total']}", flush=True)
    print(table(doc["results"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
