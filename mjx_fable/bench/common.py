"""What every part of `mjx-fable bench` shares: the JSON schema, the machine's metadata, timing helpers,
the benchmarked setup (the embedded paper config with overrides) and the number formats of the tables."""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import jax

from mjx_fable import config as config_lib
from mjx_fable import robot
from mjx_fable import problem as problem_lib


SCHEMA = 1


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def wall_stats(first: float, walls: list[float], batch: int, physics_steps: int) -> dict:
    """The timing fields every part reports: first call, median wall, physics throughput."""
    wall = median(walls)
    return {
        "first_call_s": first,
        "wall_s": wall,
        "wall_samples_s": walls,
        "physics_steps_per_s": batch * physics_steps / wall,
        "us_per_physics_step": 1e6 * wall / physics_steps,
    }


def timed(fn, repeats: int) -> list[float]:
    """Wall seconds of `repeats` calls of fn(), each blocked until its result is ready."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out


def compile_timed(jitted, *args) -> tuple[object, float, float]:
    """(compiled, trace+lower s, compile s) of a jitted function for these arguments."""
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, t1 - t0, t2 - t1


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "evosax", "numpy"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "?"
    return out


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def gpu_name() -> str | None:
    try:
        res = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
            capture_output=True, text=True, timeout=20,
        )
        return (res.stdout.strip() or None) if res.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def metadata(native_threads: int) -> dict:
    dev = jax.devices()[0]
    return {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "jax_backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "nvidia_smi": gpu_name(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "native_threads": native_threads,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": versions(),
    }


@dataclasses.dataclass(frozen=True)
class Setup:
    """What every batch size shares: the config, the native model and the JAX rollout pieces."""

    cfg: config_lib.ExperimentConfig
    steps: int  # control steps per timed rollout
    problem: problem_lib.Problem
    m: object  # mujoco.MjModel

    @property
    def substeps(self) -> int:
        return self.cfg.robot.substeps

    @property
    def physics_steps(self) -> int:
        return self.steps * self.substeps


def base_config(overrides) -> config_lib.ExperimentConfig:
    """The embedded paper config with `section.key=value` overrides (rollout.duration is set by --steps)."""
    return config_lib.load(None, list(overrides or ()))


def make_setup(steps: int, overrides=()) -> Setup:
    base = base_config(overrides)
    dur = steps * base.robot.control_period
    cfg = dataclasses.replace(base, rollout=dataclasses.replace(base.rollout, duration=dur))
    problem = problem_lib.build_problem(cfg)
    return Setup(cfg=cfg, steps=steps, problem=problem, m=robot.load_model(cfg.robot))


def fmt_rate(x: float | None) -> str:
    if x is None:
        return "-"
    if x >= 1e6:
        return f"{x / 1e6:.2f} M"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k"
    return f"{x:.0f}"


def fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def parse_batches(text: str, flag: str = "--batches") -> list[int]:
    try:
        batches = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise config_lib.ConfigError(f"{flag}: expected comma-separated integers, got {text!r}") from None
    if not batches or any(b < 1 for b in batches):
        raise config_lib.ConfigError(f"{flag}: need positive integers, got {text!r}")
    return batches
