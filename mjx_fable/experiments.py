"""Experiments on evolved genomes: evaluate a saved genome on a grid of robot variants.

The grid is robots (hip damping, encoder noise) x ground frictions x repeats, evaluated in one jitted,
vmapped call; repeats differ only in their encoder-noise draws.

Precision. In float32 (the default, as in evolution) a rollout's result depends on the batch it was
evaluated in: XLA lays out and fuses a batch of 12 differently from a batch of 1, the rounding differs,
and the walking robot is chaotic, so one genome measured 0.3252 m alone and 0.3035 m inside a batch of 12
(6 s). Repeats are therefore reported as statistics, never as one number. `x64=True` evaluates in
float64, where the batch shape changes results only at ~1e-9 (tested): use it for exact comparisons.
A saved best genome re-evaluates to its logged distance bit for bit only with the evolution's own key,
dtype and batch shape (tests/test_evolve.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_fable import config as config_lib
from mjx_fable import evolve, genome, robot, rollout


def load_genome(path: str | Path, gspec: genome.GenomeSpec, run: int | None = None) -> tuple[np.ndarray, dict]:
    """Read best_genome.json -> (physical vector in gspec order, the run's record)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        runs = doc["runs"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise config_lib.ConfigError(f"genome file {path}: not a best_genome.json ({e})") from None
    if not isinstance(runs, list) or not runs:
        raise config_lib.ConfigError(f"genome file {path}: holds no runs")
    if run is None:
        run = int(np.argmax([r.get("distance_m") or 0.0 for r in runs]))
    if not 0 <= run < len(runs):
        raise config_lib.ConfigError(f"genome file {path}: run {run} not in [0, {len(runs)})")
    try:
        x = genome.from_dict(gspec, runs[run]["params"])
    except ValueError as e:
        raise config_lib.ConfigError(f"genome file {path}: {e}") from None
    return x, runs[run]


def evaluate_genome(
    cfg: config_lib.ExperimentConfig,
    genome_path: str | Path,
    damping: list[float],
    noise: list[float],
    friction: list[float],
    repeats: int = 1,
    run: int | None = None,
    seed: int = 0,
    x64: bool = False,
) -> dict:
    """Evaluate one saved genome on robots x frictions x repeats; returns a JSON-able summary.

    x64: evaluate in float64 (results independent of the batch shape; see the module docstring).
    """
    if repeats < 1:
        raise config_lib.ConfigError(f"--repeats: must be >= 1, got {repeats}")
    vcfg = config_lib.VariantsConfig(hip_damping=tuple(damping), noise_level=tuple(noise), friction=tuple(friction))
    try:
        robot.check_cone_friction(cfg.robot.cone, vcfg.friction, "--friction")
    except ValueError as e:
        raise config_lib.ConfigError(str(e)) from None
    gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
    x, record = load_genome(genome_path, gspec, run)
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        params = jax.tree.map(lambda a: a[None], evolve.physical_to_params(cfg, gspec, jnp.asarray(x, dtype)))
        m = robot.load_model(cfg.robot)
        spec = rollout.make_spec(cfg.robot, cfg.rollout, m, cfg.cerebellum)
        base = robot.grid(vcfg.hip_damping, vcfg.noise_level, vcfg.friction)
        n_base = base.hip_damping.shape[0]
        variants = jax.tree.map(lambda a: jnp.concatenate([a] * repeats), base)  # repeat-major
        model_b, in_axes = robot.batch_model(mjx.put_model(m), spec.index, variants)
        metrics, _ = rollout.make_evaluate(spec, in_axes)(model_b, variants, params, jax.random.key(seed))
        metrics = jax.tree.map(lambda a: np.asarray(a[0]).reshape((repeats, n_base) + a.shape[2:]), metrics)

    rows = []
    for i in range(n_base):
        rows.append(
            {
                "hip_damping": float(base.hip_damping[i]),
                "noise_level": float(base.noise_level[i]),
                "friction": float(base.friction_values[i, 0]),
                "distance_mean": float(np.mean(metrics.distance[:, i])),
                "distance_std": float(np.std(metrics.distance[:, i])),
                "distance_min": float(np.min(metrics.distance[:, i])),
                "distance_max": float(np.max(metrics.distance[:, i])),
                "forward_mean": float(np.mean(metrics.forward[:, i])),
                "forward_std": float(np.std(metrics.forward[:, i])),
                "rmse_mean": float(np.mean(metrics.rmse[:, i])),
                "rmse_std": float(np.std(metrics.rmse[:, i])),
                "fallen": int(np.sum(metrics.fallen[:, i])),
                "invalid": int(np.sum(metrics.invalid[:, i])),
                "distance": metrics.distance[:, i].tolist(),
            }
        )
    return {
        "genome": str(genome_path),
        "run": record.get("run"),
        "params": record["params"],
        "config": config_lib.to_dict(cfg),
        "repeats": repeats,
        "dtype": "float64" if x64 else "float32",
        "rows": rows,
    }
