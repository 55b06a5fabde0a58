"""Memory of a batch of rollouts, estimated before the batch is built, and the refusal when it cannot fit.

A batched rollout program holds, per rollout, its scan carry (the physics state and the controller's:
CPG, PID, the cerebellum's LWPR models) several times over (the carry and its update, MJX's step
temporaries) and its decimated trace (the output and its buffer). XLA's memory analysis of the flat
evaluator (`scripts/memory_per_rollout.py`; BENCHMARKS.md, "Memory per rollout") measured 1.36-2.83
times the carry without a trace and 27.8 kB (pid, 60 s) to 1066 kB (pid + cerebellum K = 128, 60 s,
a trace every 10 steps) per rollout; `rollout_bytes` takes MEMORY_PER_CARRY = 3 times the carry plus
twice the trace, which lies above every measurement and within 2.2 times of it (tests/test_memory.py).

`check` turns an estimate that exceeds the free memory into a `ConfigError` naming the key to lower
(the CLI prints it as one line, exit status 2), before anything is allocated: XLA would stop with
RESOURCE_EXHAUSTED, numpy with a MemoryError, after minutes of compiling. The estimate is of the
rollouts only; what it misses the CLI catches the same way (cli.main).
"""

from __future__ import annotations

import os

import jax
import numpy as np

from mjx_fable.errors import ConfigError

# Peak memory of one rollout in the batched program ~ this many times its scan carry (see above).
MEMORY_PER_CARRY = 3
TRACE_NUMBERS = 64  # numbers one trace record holds (rollout.Trace: 57 at 4 legs), rounded up


def tree_bytes(tree) -> int:
    """Bytes of the arrays (or shape structs) of a pytree."""
    return int(sum(np.prod(a.shape) * np.dtype(a.dtype).itemsize for a in jax.tree.leaves(tree) if hasattr(a, "shape")))


def carry_bytes(spec) -> int:
    """Bytes of one rollout's scan carry under `spec` (a rollout.RolloutSpec): its physics state and its
    controller's state."""
    dtype = spec.data0.qpos.dtype
    return tree_bytes(spec.data0) + tree_bytes(jax.eval_shape(lambda: spec.controller.init(dtype)))


def trace_bytes(records: int, itemsize: int) -> int:
    """Bytes of one rollout's trace of `records` records."""
    return int(records) * TRACE_NUMBERS * int(itemsize)


# What makes a rollout's memory large (rollout_parts' keys), in words, and what to change about it.
PARTS = {
    "physics": ("the physics state", None),
    "cerebellum.max_rfs": ("the cerebellum's receptive-field slots", "cerebellum.max_rfs"),
    "trace": ("its trace", "the rollout's duration (or raise its trace_every)"),
}


def rollout_parts(spec) -> dict[str, int]:
    """rollout_bytes split by what sizes it (PARTS' keys)."""
    dtype = spec.data0.qpos.dtype
    records = spec.n_steps // spec.block if spec.cfg.trace_every else 0
    ctrl = tree_bytes(jax.eval_shape(lambda: spec.controller.init(dtype)))
    return {"physics": MEMORY_PER_CARRY * tree_bytes(spec.data0), "cerebellum.max_rfs": MEMORY_PER_CARRY * ctrl,
            "trace": 2 * trace_bytes(records, np.dtype(dtype).itemsize)}


def rollout_bytes(spec) -> int:
    """Estimated bytes one rollout needs in a batched program of `spec` (on the device it runs on)."""
    records = spec.n_steps // spec.block if spec.cfg.trace_every else 0
    return MEMORY_PER_CARRY * carry_bytes(spec) + 2 * trace_bytes(records, np.dtype(spec.data0.qpos.dtype).itemsize)


def _host_available() -> int:
    """The host's available memory (MemAvailable: free plus what the kernel can reclaim), else its free pages."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


def available_bytes(on_host: bool = False) -> int:
    """Free memory where a program runs: the default device's (bytes_limit - bytes_in_use, where it reports
    them: GPUs) unless `on_host` (native physics beside an accelerator, or host-side arrays), else the host's."""
    if not on_host:
        try:
            stats = jax.local_devices()[0].memory_stats()  # this process's (a run over several: each its own)
        except Exception:  # CPU devices report none
            stats = None
        if stats and "bytes_limit" in stats:
            return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    return _host_available()


def where(on_host: bool = False) -> str:
    """Words for the memory `available_bytes(on_host)` reads."""
    if on_host or jax.default_backend() == "cpu":
        return "on the host"
    dev = jax.local_devices()[0]
    return f"on the {getattr(dev, 'device_kind', str(dev))}"


def size(n_bytes: float) -> str:
    """1234567 -> '1.2 MB' (decimal units)."""
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            v = n_bytes / scale
            return f"{v:,.0f} {unit}" if v >= 1000 else f"{v:.3g} {unit}"
    return f"{int(n_bytes)} B"


def check(key: str, what: str, n: int, per_rollout: float, on_host: bool, lower: str, extra_bytes: float = 0.0,
          parts: dict[str, float] | None = None) -> None:
    """ConfigError unless `n` rollouts of `per_rollout` bytes (plus `extra_bytes`) fit in the free memory
    `available_bytes(on_host)`. The message names `key` and what to lower; with `parts` (rollout_parts),
    the part that dominates a rollout is named too, and where one rollout alone cannot fit it is the
    key to lower (a huge cerebellum.max_rfs is not fixed by a smaller population)."""
    need = float(n) * float(per_rollout) + float(extra_bytes)
    free = available_bytes(on_host)
    if need <= free:
        return
    big, big_bytes = max((parts or {"physics": 0.0}).items(), key=lambda kv: kv[1])
    words, fix = PARTS[big]
    dominates = parts is not None and fix is not None and big_bytes >= 0.5 * per_rollout
    if dominates and per_rollout > free:  # no count of rollouts fits: name what makes one rollout large
        lead = big if fix == big else key  # a config key leads the line when it is what to lower
        raise ConfigError(f"{lead}: one rollout alone needs about "
                          f"{size(per_rollout)} of memory (estimated; mostly {words}), more than the {size(free)} free "
                          f"{where(on_host)}; lower {fix}")
    mostly = f"; each rollout's {size(per_rollout)} is mostly {words} ({fix})" if dominates else ""
    raise ConfigError(
        f"{key}: {what} ({n:,} rollouts x {size(per_rollout)}) needs about {size(need)} of memory (estimated), "
        f"more than the {size(free)} free {where(on_host)}; lower {lower}{mostly}")
