"""Throughput of batched LWPR updates: B independent 5-input models, K receptive-field slots each.

One jitted call runs ``--steps`` control steps with ``lax.scan``; every step updates all B models
(``vmap`` of ``lwpr.update``), optionally followed by a prediction of each (``--with-predict``, what the
cerebellum does every step). The cost of the branch-free update does not depend on the data or on how
many slots are in use (all K are computed), so the inputs are uniform noise generated on the device.

Usage (CPU or GPU, jax and numpy only):

    python scripts/bench_lwpr.py --out bench_lwpr.json
    python scripts/bench_lwpr.py --batches 4,4096,65536 --capacities 32,64,128 --out gpu.json

The reference C library (1.2.6) takes about 1-4 us for one update of one model on one core; the table
gives the aggregate-throughput ratio against both ends of that range.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import mjx_fable  # noqa: F401  (first: sets the jaxlib 0.10.2 XLA:CPU workaround before jax computes)

import jax
import jax.numpy as jnp
import numpy as np

from mjx_fable.control import lwpr  # noqa: E402

C_LIBRARY_US = (1.0, 4.0)  # reference library, one update of one model, one core
N_IN = 5


def cerebellum_config(max_rfs: int) -> lwpr.LWPRConfig:
    """The paper's LWPR hyper-parameters (docs/decisions.md, "Cerebellum"), rest at the library defaults."""
    return lwpr.LWPRConfig(n_in=N_IN, max_rfs=max_rfs, init_D=0.7, init_alpha=500.0, w_gen=0.6,
                           add_threshold=0.95)


def make_run(config: lwpr.LWPRConfig, n_steps: int, with_predict: bool):
    """Jitted (key, states) -> states after n_steps updates of every model."""

    def one_model(state, x, y):
        state, y_fit, _ = lwpr.update(config, state, x, y)
        if with_predict:
            y_pred, _ = lwpr.predict(config, state, x)
            y_fit = y_fit + y_pred
        return state, y_fit

    def step(carry, key):
        states, acc = carry
        batch = states.n_rfs.shape[0]
        x = jax.random.uniform(key, (batch, N_IN), minval=-1.0, maxval=1.0)  # x ~ U[-1, 1]^5
        y = jnp.sin(x[:, 0]) + 0.5 * x[:, 1] * x[:, 2]
        states, out = jax.vmap(one_model)(states, x.astype(acc.dtype), y.astype(acc.dtype))
        return (states, acc + jnp.sum(out)), None

    @jax.jit
    def run(key, states):
        acc = jnp.zeros((), states.rfs.c.dtype)
        (states, acc), _ = jax.lax.scan(step, (states, acc), jax.random.split(key, n_steps))
        return states, acc

    return run


def state_bytes(config: lwpr.LWPRConfig, dtype) -> int:
    state = lwpr.init(config, dtype)
    return int(sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(state)))


def bench_one(batch: int, max_rfs: int, n_steps: int, repeats: int, dtype, with_predict: bool):
    config = cerebellum_config(max_rfs)
    run = make_run(config, n_steps, with_predict)
    states = jax.jit(jax.vmap(lambda _: lwpr.init(config, dtype)))(jnp.arange(batch))
    key = jax.random.key(0)
    t0 = time.perf_counter()
    states, acc = run(key, states)  # compile + first run; also fills some slots
    jax.block_until_ready(acc)
    compile_s = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        key, sub = jax.random.split(key)
        t0 = time.perf_counter()
        states, acc = run(sub, states)
        jax.block_until_ready((states, acc))
        times.append(time.perf_counter() - t0)
    best = min(times)
    step_s = best / n_steps
    updates_per_s = batch * n_steps / best
    c_lib_per_s = [1e6 / us for us in C_LIBRARY_US]
    finite = bool(np.isfinite(float(acc)))
    return {
        "batch": batch, "max_rfs": max_rfs, "n_in": N_IN, "steps": n_steps, "repeats": repeats,
        "dtype": jnp.dtype(dtype).name, "with_predict": with_predict,
        "compile_and_first_run_s": compile_s, "times_s": times, "step_ms": step_s * 1e3,
        "us_per_model_update": step_s / batch * 1e6, "updates_per_s": updates_per_s,
        "ratio_vs_c_library": [updates_per_s / c for c in c_lib_per_s],
        "mean_fields_in_use": float(np.mean(np.asarray(states.n_rfs))),
        "state_bytes_per_model": state_bytes(config, dtype), "finite": finite,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="4,4096,65536",
                        help="comma-separated numbers of independent models B (default 4, 4·1024, 4·16384)")
    parser.add_argument("--capacities", default="32,64,128", help="comma-separated K (max_rfs)")
    parser.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls; the best is reported")
    parser.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    parser.add_argument("--with-predict", action="store_true",
                        help="also predict each model after its update (the cerebellum's step)")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.dtype(args.dtype)
    batches = [int(b) for b in args.batches.split(",")]
    capacities = [int(k) for k in args.capacities.split(",")]

    rows = []
    header = (f"{'B':>7} {'K':>4} {'step ms':>9} {'us/update':>10} {'updates/s':>11} "
              f"{'x C (1us)':>9} {'x C (4us)':>9} {'MB/model':>8} {'compile s':>9}")
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"dtype {dtype.name}, steps {args.steps}, predict {args.with_predict}")
    print(header)
    for batch in batches:
        for k in capacities:
            r = bench_one(batch, k, args.steps, args.repeats, dtype, args.with_predict)
            rows.append(r)
            print(f"{batch:>7} {k:>4} {r['step_ms']:>9.3f} {r['us_per_model_update']:>10.4f} "
                  f"{r['updates_per_s']:>11.3e} {r['ratio_vs_c_library'][0]:>9.3f} "
                  f"{r['ratio_vs_c_library'][1]:>9.3f} {r['state_bytes_per_model'] / 1e6:>8.3f} "
                  f"{r['compile_and_first_run_s']:>9.1f}", flush=True)

    # Linearity in K: per-step time relative to the smallest K, against K / K_min.
    scaling = {}
    for batch in batches:
        mine = sorted((r for r in rows if r["batch"] == batch), key=lambda r: r["max_rfs"])
        base = mine[0]
        scaling[str(batch)] = [{"max_rfs": r["max_rfs"], "k_ratio": r["max_rfs"] / base["max_rfs"],
                                "time_ratio": r["step_ms"] / base["step_ms"]} for r in mine]
        print(f"B={batch}: step time vs K: " + ", ".join(
            f"K={s['max_rfs']}: x{s['time_ratio']:.2f} (K x{s['k_ratio']:.0f})"
            for s in scaling[str(batch)]))
    result = {
        "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
        "jax": jax.__version__, "host": platform.node(), "cpu_count": os.cpu_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "c_library_us_per_update": list(C_LIBRARY_US), "rows": rows, "k_scaling": scaling,
    }
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
