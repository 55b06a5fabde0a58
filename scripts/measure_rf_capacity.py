"""How many receptive fields does a leg's LWPR grow in a rollout? The measurement behind the default
``cerebellum.max_rfs``.

Runs ``--n`` rollouts of the pid+cerebellum controller (the config's defaults: robot, actuator and
cerebellum as shipped) with a large capacity ``--max-rfs`` in one jitted, vmapped call: the Table 1
initial gait (14-D genome, PID at Table 2's gains) plus ``n - 1`` uniform 17-D genomes (CPG + PID inside
the Table 1/2 box), each paired with one random robot: hip damping ~ U(0.08, 0.25), encoder noise ~
U(0, 0.10) (or exactly ``--noise``), ground friction ~ U(0.3, 1.0). Reports the largest number of fields
any leg reached, per rollout and overall, the overflow (must be 0 for the measurement to stand:
otherwise raise ``--max-rfs``) and the wall time.

How the default K follows from it: ``recommended_max_rfs`` = the measured maximum times ``--margin``
(default 1.5: room for genomes and robots the sample did not draw), rounded up to a multiple of 8.

Usage:

    python scripts/measure_rf_capacity.py --duration 120 --n 16 --noise 0.05 --max-rfs 128 --out rf_capacity.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time

import mjx_fable  # noqa: F401  (first: sets the jaxlib 0.10.2 XLA:CPU workaround before jax computes)

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_fable import genome, physics, robot, rollout
from mjx_fable.control import cerebellum


def sample(key: jax.Array, n: int, rcfg: rollout.RolloutConfig, noise: float | None = None
           ) -> tuple[list[str], rollout.Params, robot.Variant]:
    """n genomes (Table 1 initial first) and n robots, paired one to one."""
    k_gen, k_rob, k_mu = jax.random.split(key, 3)
    g14, g17 = genome.genome_spec(evolve_pid=False), genome.genome_spec(evolve_pid=True)

    def decode(gspec, x):
        c, p = genome.decode(gspec, x, fixed_pid=genome.FIXED_PID, coupling=rcfg.coupling, gamma=rcfg.gamma)
        return rollout.Params(c, p)

    first = decode(g14, genome.to_physical(g14, genome.initial_search(g14)))
    z = jax.random.uniform(k_gen, (n - 1, g17.size))  # U(0, 1) per search coordinate: uniform in the box
    rest = jax.vmap(lambda zi: decode(g17, genome.to_physical(g17, zi)))(z)
    params = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)
    damping, drawn = robot.random_robots(k_rob, n)  # U(0.08, 0.25), U(0, 0.10)
    noise = drawn if noise is None else np.full(n, noise)
    mu = jax.random.uniform(k_mu, (n,), minval=0.3, maxval=1.0)  # U(0.3, 1.0)
    variants = robot.stack_variants([
        robot.make_variant(float(damping[i]), float(noise[i]), ((0.0, float(mu[i])),)) for i in range(n)])
    return ["table1_initial"] + [f"random_{i}" for i in range(1, n)], params, variants


def measure(duration: float, n: int, max_rfs: int, seed: int, noise: float | None = None) -> dict:
    rc = robot.RobotConfig()  # as shipped (robot.backend auto: native MuJoCo on a CPU)
    rcfg = rollout.RolloutConfig(duration=duration, controller="pid+cerebellum")
    m = robot.load_model(rc)
    spec = rollout.make_spec(rc, rcfg, m, cerebellum.CerebellumConfig(max_rfs=max_rfs))
    k_sample, k_run = jax.random.split(jax.random.key(seed))
    names, params, variants = sample(k_sample, n, rcfg, noise)
    spec = rollout.for_call(spec, n)
    run = rollout.make_evaluate_flat(spec)
    args = physics.to_device(spec.backend, (mjx.put_model(m), variants, params, jax.random.split(k_run, n)))
    with physics.device(spec.backend):
        t0 = time.perf_counter()
        compiled = run.lower(*args).compile()
        t1 = time.perf_counter()
        met = jax.device_get(compiled(*args)[0])
    wall = time.perf_counter() - t1
    per = [{"name": names[i], "hip_damping": float(variants.hip_damping[i]),
            "noise_level": float(variants.noise_level[i]), "friction": float(variants.friction_values[i, 0]),
            "n_rfs_max": np.asarray(met.n_rfs_max[i]).tolist(), "n_overflow": np.asarray(met.n_overflow[i]).tolist(),
            "rmse": float(met.rmse[i]), "rmse_window": float(met.rmse_window[i]), "invalid": bool(met.invalid[i])}
           for i in range(n)]
    return {
        "duration_s": duration, "n_rollouts": n, "max_rfs": max_rfs, "seed": seed,
        "noise_level": "U(0, 0.10)" if noise is None else noise, "backend": spec.backend,
        "robot": dataclasses.asdict(rc), "cerebellum": dataclasses.asdict(cerebellum.CerebellumConfig(max_rfs=max_rfs)),
        "max_fields_per_leg": int(np.max(met.n_rfs_max)),
        "max_fields_per_leg_valid": int(np.max(np.where(met.invalid[:, None], 0, met.n_rfs_max))),
        "total_overflow": int(np.sum(met.n_overflow)), "invalid": int(np.sum(met.invalid)),
        "compile_s": round(t1 - t0, 1), "run_s": round(wall, 1),
        "ms_per_control_step_of_the_batch": round(1e3 * wall / spec.n_steps, 2),
        "machine": f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
                   f"{jax.devices()[0].platform}".strip(),
        "rollouts": per,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=120.0, help="s per rollout")
    ap.add_argument("--n", type=int, default=16, help="rollouts (genome-robot pairs)")
    ap.add_argument("--max-rfs", type=int, default=128, help="capacity K while measuring")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=None, help="encoder noise of every robot (default: U(0, 0.10))")
    ap.add_argument("--margin", type=float, default=1.5, help="recommended K = ceil8(margin x measured maximum)")
    ap.add_argument("--out", default=None, help="write the JSON result here")
    a = ap.parse_args()
    res = measure(a.duration, a.n, a.max_rfs, a.seed, a.noise)
    res["margin"] = a.margin
    res["recommended_max_rfs"] = int(8 * math.ceil(a.margin * res["max_fields_per_leg"] / 8))
    text = json.dumps(res, indent=1)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text)
    summary = {k: v for k, v in res.items() if k != "rollouts"}
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
