"""Physics validation of the Fable MJCF in MJX (issue 2, item 4; results in docs/physics.md).

Three parts, each printed as a table and written to JSON with --out:

* parity:   the same MJCF (robot.load_model) in native MuJoCo (float64, mj_step) and in MJX (float32,
            and float64 under jax x64 to separate round-off from the solver implementation), from the
            standing keyframe under the same open-loop hip torques (sinusoids within +-1.56 N m).
            Optionally (`--closed-loop`) also the real PID + CPG rollout against the same controller
            driving native MuJoCo.
* timestep: mean distance walked by reference gaits (Table 1 initial gait with the fixed PID of Table 2,
            plus random in-bound 17-D genomes with fixed seeds) over several encoder-noise draws, for
            candidate (timestep, iterations) settings against a reference with a 4x smaller timestep and
            MuJoCo's default solver settings (iterations 100, ls_iterations 50); plus microseconds per
            control step per robot on this machine.
* bounds:   corner genomes of the Table 1/2 box (all-lower, all-upper, mixed and random corners) on
            extreme robot variants in one batched `rollout.make_evaluate` call; counts invalid rollouts.

Usage:
    python scripts/validate_physics.py --part all --out results/physics.json
    python scripts/validate_physics.py --part timestep --reference mjx --seeds 3   # MJX reference (slow)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import time
from pathlib import Path

import mjx_fable  # noqa: F401  (first: quiet mjx import, jaxlib 0.10.2 XLA:CPU workaround)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_fable import genome, robot, rollout
from mjx_fable.control import cpg, pid

# Open-loop torque pattern of the parity check: tau_i(t) = A sin(2 pi f_i t + phase_i), |tau| <= A < 1.56.
OPEN_LOOP_AMP = 1.0  # N m
OPEN_LOOP_FREQ = (1.5, 2.0, 1.75, 2.25)  # Hz, one per hip, different so the body rocks and the feet slide
OPEN_LOOP_PHASE = (0.0, 1.0, 2.0, 3.0)  # rad

DEFAULT_SOLVER = dict(iterations=100, ls_iterations=50)  # MuJoCo's own defaults (mjOption)
GAIT_NOISE = 0.05  # encoder noise of the timestep study, fraction of the signal (paper range 0-10 %)


# --------------------------------------------------------------------------------------------- parity
def open_loop_torques(n_steps: int, dt: float) -> np.ndarray:
    """shape=(n_steps, 4), N m: the sinusoidal hip torques applied at physics steps 0..n_steps-1."""
    t = np.arange(n_steps)[:, None] * dt
    return OPEN_LOOP_AMP * np.sin(2 * np.pi * np.asarray(OPEN_LOOP_FREQ) * t + np.asarray(OPEN_LOOP_PHASE))


def native_open_loop(m: mujoco.MjModel, torques: np.ndarray) -> np.ndarray:
    """qpos after each mj_step (float64), shape=(n_steps, nq), from the standing keyframe."""
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    out = np.empty((len(torques), m.nq))
    for k, u in enumerate(torques):
        d.ctrl[:] = u
        mujoco.mj_step(m, d)
        out[k] = d.qpos
    return out


def make_mjx_open_loop(m: mujoco.MjModel):
    """A jitted `run(torques) -> qpos (n_steps, nq)`: lax.scan of mjx.step from the standing keyframe.

    The dtype follows jax's x64 flag at call time of this factory (float32 by default).
    """
    mx = mjx.put_model(m)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    dx0 = mjx.put_data(m, d)
    # Under x64 mjx.step returns int64 contact indices where put_data made int32: align the carry dtypes.
    out = jax.eval_shape(mjx.step, mx, dx0)
    dx0 = jax.tree.map(lambda x, o: x.astype(o.dtype), dx0, out)

    @jax.jit
    def run(torques):
        def f(dx, u):
            dx = mjx.step(mx, dx.replace(ctrl=u))
            return dx, dx.qpos

        return jax.lax.scan(f, dx0, torques)[1]

    return run


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between unit quaternions (w, x, y, z), along the last axis."""
    q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
    q2 = q2 / np.linalg.norm(q2, axis=-1, keepdims=True)
    dot = np.clip(np.abs(np.sum(q1 * q2, axis=-1)), 0.0, 1.0)
    return 2.0 * np.arccos(dot)


def state_errors(q_ref: np.ndarray, q: np.ndarray, hip_qpos: np.ndarray) -> dict:
    """Max and final errors of torso position (m), orientation (rad) and hip angles (rad)."""
    pos = np.linalg.norm(q[:, :3] - q_ref[:, :3], axis=-1)
    ori = quat_angle(q[:, 3:7], q_ref[:, 3:7])
    hip = np.max(np.abs(q[:, hip_qpos] - q_ref[:, hip_qpos]), axis=-1)
    return {
        "torso_pos_max_m": float(pos.max()), "torso_pos_final_m": float(pos[-1]),
        "torso_ori_max_rad": float(ori.max()), "torso_ori_final_rad": float(ori[-1]),
        "hip_max_rad": float(hip.max()), "hip_final_rad": float(hip[-1]),
    }


def trajectory_scale(q_ref: np.ndarray, hip_qpos: np.ndarray) -> dict:
    """How much the native trajectory moves (so that small errors mean something)."""
    return {
        "torso_travel_m": float(np.linalg.norm(q_ref[-1, :3] - q_ref[0, :3])),
        "torso_tilt_max_rad": float(quat_angle(q_ref[:, 3:7], np.broadcast_to([1.0, 0, 0, 0], q_ref[:, 3:7].shape)).max()),
        "hip_swing_max_rad": float(np.max(np.abs(q_ref[:, hip_qpos]))),
    }


def _parse_set(text: str) -> tuple[str, object]:
    """`--set key=value` -> (key, value) for RobotConfig: true/false, numbers, else the string."""
    key, _, value = text.partition("=")
    fields = {f.name for f in dataclasses.fields(robot.RobotConfig)}
    if key not in fields:
        raise SystemExit(f"--set {text}: {key!r} is not a RobotConfig field ({sorted(fields)})")
    if value in ("true", "false"):
        return key, value == "true"
    for cast in (int, float):
        try:
            return key, cast(value)
        except ValueError:
            pass
    return key, value


def part_parity(rcfg: robot.RobotConfig, horizons_s: tuple[float, ...]) -> dict:
    m = robot.load_model(rcfg)
    idx = robot.robot_index(m)
    n = int(round(max(horizons_s) / rcfg.timestep))
    torques = open_loop_torques(n, rcfg.timestep)
    q_native = native_open_loop(m, torques)
    results = {"torques": {"amp_Nm": OPEN_LOOP_AMP, "freq_hz": OPEN_LOOP_FREQ, "phase_rad": OPEN_LOOP_PHASE},
               "rows": []}
    for precision in ("float32", "float64"):
        with jax.enable_x64(precision == "float64"):
            run = make_mjx_open_loop(m)
            dtype = jnp.float64 if precision == "float64" else jnp.float32
            q_mjx = np.asarray(run(jnp.asarray(torques, dtype)), np.float64)
        for h in horizons_s:
            k = int(round(h / rcfg.timestep))
            row = {"mjx": precision, "horizon_s": h, "steps": k,
                   **state_errors(q_native[:k], q_mjx[:k], idx.hip_qpos),
                   **trajectory_scale(q_native[:k], idx.hip_qpos)}
            results["rows"].append(row)
    return results


# --------------------------------------------------------------------------- closed loop (native)
def native_closed_loop(m: mujoco.MjModel, rcfg: robot.RobotConfig, rcfg_roll: rollout.RolloutConfig,
                       params: rollout.Params, noise_level: float, key: jax.Array, trace_every: int = 0):
    """The rollout's control loop (CPG -> encoder noise -> PID -> clip) driving native MuJoCo (float64).

    The controller is the same jitted float32 JAX code as in rollout.py, fed the native state every control
    period, with the same noise draws (fold_in(key, k)); only the physics differs. Returns (distance m over
    the whole run, hip angles at every `trace_every` control steps (N, 4) or None).
    """
    idx = robot.robot_index(m)
    dt = rcfg.control_period
    n_ctrl = int(round(rcfg_roll.duration / dt))
    low = jnp.asarray(idx.joint_low, jnp.float32)
    high = jnp.asarray(idx.joint_high, jnp.float32)

    @jax.jit
    def controller(c_state, p_state, q, k):
        c_state, theta = cpg.step(params.cpg, c_state, dt)
        theta_ref = jnp.clip(theta, low, high)
        eps = jax.random.normal(jax.random.fold_in(key, k), (4,))
        q_meas = q + noise_level * jnp.abs(q) * eps
        p_state, u_fb = pid.step(params.pid, p_state, theta_ref - q_meas, dt)
        return c_state, p_state, jnp.clip(u_fb, -robot.MOTOR_LIMIT, robot.MOTOR_LIMIT)

    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    xy0 = d.qpos[:2].copy()
    c_state, p_state = cpg.init(params.cpg, rcfg_roll.cpg_r0), pid.init(4, jnp.float32)
    trace = []
    for k in range(n_ctrl):
        q = jnp.asarray(d.qpos[idx.hip_qpos], jnp.float32)
        c_state, p_state, torque = controller(c_state, p_state, q, jnp.int32(k))
        d.ctrl[:] = np.asarray(torque, np.float64)
        for _ in range(rcfg.substeps):
            mujoco.mj_step(m, d)
        if trace_every and (k + 1) % trace_every == 0:
            trace.append(d.qpos[idx.hip_qpos].copy())
    distance = float(np.linalg.norm(d.qpos[:2] - xy0))
    return distance, (np.array(trace) if trace_every else None)


# --------------------------------------------------------------------------------------- friction
FRICTIONS = (0.0, 1e-4, 1e-3, 1e-2, 0.05, 0.3, 1.0)


def part_friction(base: robot.RobotConfig, horizon_s: float) -> dict:
    """Open-loop torques at low ground friction, both friction cones, native and MJX (float32).

    Reports whether the state stays finite and the torso height range (m): a torso above ~0.12 m or
    below the floor means the contact solver blew up.
    """
    n = int(round(horizon_s / base.timestep))
    torques = open_loop_torques(n, base.timestep)
    rows = []
    warnings = []
    mujoco.set_mju_user_warning(warnings.append)  # instabilities are expected here; keep MUJOCO_LOG.TXT away
    for cone in ("pyramidal", "elliptic"):
        rcfg = dataclasses.replace(base, cone=cone)
        m = robot.load_model(rcfg)
        idx = robot.robot_index(m)
        mx = mjx.put_model(m)
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        dx0 = mjx.put_data(m, d)

        @jax.jit
        def run(mus, u_seq):
            def one(mu):
                mm = mx.tree_replace({"geom_friction": mx.geom_friction.at[idx.friction_geoms, 0].set(mu)})
                return jax.lax.scan(lambda dx, u: (lambda d1: (d1, d1.qpos[2]))(mjx.step(mm, dx.replace(ctrl=u))),
                                    dx0, u_seq)[1]

            return jax.vmap(one)(mus)

        z_mjx = np.asarray(run(jnp.asarray(FRICTIONS, jnp.float32), jnp.asarray(torques, jnp.float32)))
        for mu, zm in zip(FRICTIONS, z_mjx):
            m.geom_friction[idx.friction_geoms, 0] = mu
            zn = native_open_loop(m, torques)[:, 2]  # native MuJoCo resets the state on NaN: check the range
            row = {"cone": cone, "friction": mu,
                   "native_z_min_m": float(zn.min()), "native_z_max_m": float(zn.max()),
                   "native_ok": bool(np.isfinite(zn).all() and 0.0 < zn.min() and zn.max() < 0.12),
                   "mjx_finite": bool(np.isfinite(zm).all()),
                   "mjx_z_min_m": float(np.nanmin(zm)) if np.isfinite(zm).any() else float("nan"),
                   "mjx_z_max_m": float(np.nanmax(zm)) if np.isfinite(zm).any() else float("nan")}
            row["mjx_ok"] = bool(row["mjx_finite"] and 0.0 < row["mjx_z_min_m"] and row["mjx_z_max_m"] < 0.12)
            rows.append(row)
    mujoco.set_mju_user_warning(None)
    return {"horizon_s": horizon_s, "iterations": base.iterations, "timestep": base.timestep,
            "native_warnings": len(warnings), "rows": rows}


# ------------------------------------------------------------------------------------------ gaits
def reference_gaits(n_random: int, seed: int, rcfg_roll: rollout.RolloutConfig) -> tuple[list[str], rollout.Params]:
    """Table 1 initial gait (14-D genome decoded with genome.FIXED_PID) and `n_random` gaits from
    uniform 17-D genomes (CPG + PID inside the Table 1/2 box), stacked along a leading axis."""
    names, params = [], []
    g14 = genome.genome_spec(evolve_pid=False)
    x = genome.to_physical(g14, genome.initial_search(g14))
    c, p = genome.decode(g14, x, fixed_pid=genome.FIXED_PID, coupling=rcfg_roll.coupling, gamma=rcfg_roll.gamma)
    names.append("table1_initial")
    params.append(rollout.Params(c, p))
    g17 = genome.genome_spec(evolve_pid=True)
    z = jax.random.uniform(jax.random.key(seed), (n_random, g17.size))  # U(0, 1) per search coordinate
    for i in range(n_random):
        c, p = genome.decode(g17, genome.to_physical(g17, z[i]), fixed_pid=genome.FIXED_PID,
                             coupling=rcfg_roll.coupling, gamma=rcfg_roll.gamma)
        names.append(f"random_{seed}_{i}")
        params.append(rollout.Params(c, p))
    return names, _stack(params)


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *trees)


def build_evaluate(rcfg: robot.RobotConfig, rcfg_roll: rollout.RolloutConfig, variants: robot.Variant):
    """(evaluate, batched model) for a robot config; evaluate(model, variants, params, key)."""
    m = robot.load_model(rcfg)
    spec = rollout.for_call(rollout.make_spec(rcfg, rcfg_roll, m), variants.hip_damping.shape[0])
    model_b, in_axes = robot.batch_model(mjx.put_model(m), spec.index, variants)
    return rollout.make_evaluate(spec, in_axes), model_b


# --------------------------------------------------------------------------------------- timestep
def parse_candidates(text: str) -> list[tuple[float, int, int, str | None]]:
    """'0.002:4:8,0.002:4:8:pyramidal' -> [(timestep, iterations, ls_iterations, cone or None), ...]."""
    out = []
    for item in text.split(","):
        parts = item.split(":")
        if len(parts) not in (3, 4):
            raise ValueError(f"--candidates: expected dt:iterations:ls_iterations[:cone], got {item!r}")
        out.append((float(parts[0]), int(parts[1]), int(parts[2]), parts[3] if len(parts) == 4 else None))
    return out


def measure_setting(rcfg, rcfg_roll, variants, params, key) -> dict:
    """Distances (P, V) of one physics setting, compile time and run time of a second call."""
    evaluate, model_b = build_evaluate(rcfg, rcfg_roll, variants)
    t0 = time.perf_counter()
    jax.block_until_ready(evaluate(model_b, variants, params, jax.random.key(12345)))  # compile + warm-up
    t1 = time.perf_counter()
    metrics, _ = evaluate(model_b, variants, params, key)
    jax.block_until_ready(metrics)
    t2 = time.perf_counter()
    n_rollouts = metrics.distance.size
    n_ctrl = rcfg.steps(rcfg_roll.duration)
    return {
        "distance": np.asarray(metrics.distance, np.float64),
        "invalid": int(np.sum(np.asarray(metrics.invalid))),
        "fallen": int(np.sum(np.asarray(metrics.fallen))),
        "compile_s": t1 - t0 - (t2 - t1),
        "run_s": t2 - t1,
        "us_per_ctrl_step": (t2 - t1) / (n_ctrl * n_rollouts) * 1e6,
    }


def part_timestep(base: robot.RobotConfig, candidates, ref_dt: float, duration: float, n_seeds: int,
                  n_random: int, gait_seed: int, native_ref: bool, reference: str = "mjx") -> dict:
    """reference="mjx": the reference setting runs in MJX (float32) like the candidates; "native": it runs
    in native MuJoCo (float64, where the default tolerance is reachable) with the same controller and noise
    draws, which costs ~100x less on a CPU and so allows more noise draws."""
    rcfg_roll = rollout.RolloutConfig(duration=duration)
    names, params = reference_gaits(n_random, gait_seed, rcfg_roll)
    # n_seeds copies of the nominal robot with encoder noise: make_evaluate splits the key over variants,
    # so each copy sees its own noise draws (the same draws for every physics setting).
    variants = robot.stack_variants([robot.make_variant(noise_level=GAIT_NOISE)] * n_seeds)
    key = jax.random.key(0)

    settings = [("reference", dataclasses.replace(base, timestep=ref_dt, **DEFAULT_SOLVER))] if reference == "mjx" else []
    ref = None
    out = {}
    if reference == "native" or native_ref:
        out["native_reference"] = native_timestep_reference(base, ref_dt, rcfg_roll, names, params, n_seeds, key)
        if reference == "native":
            ref_draws = np.asarray(out["native_reference"]["distance"])  # (gaits, draws)
            ref = ref_draws.mean(axis=1)
    settings += [(f"dt={dt:g} it={it} ls={ls}" + (f" {cone}" if cone else ""),
                  dataclasses.replace(base, timestep=dt, iterations=it, ls_iterations=ls, cone=cone or base.cone))
                 for dt, it, ls, cone in candidates]
    rows = []
    for label, rcfg in settings:
        res = measure_setting(rcfg, rcfg_roll, variants, params, key)
        mean_per_gait = res["distance"].mean(axis=1)  # over noise draws
        if ref is None:
            ref_draws, ref = res["distance"], mean_per_gait
        rel = (mean_per_gait - ref) / ref
        # Standard error of the relative change over the noise draws (paired: the same draws in both).
        diff = res["distance"] - ref_draws
        se = diff.std(axis=1, ddof=1) / np.sqrt(n_seeds) / ref if n_seeds > 1 else np.full_like(ref, np.nan)
        row = {
            "rel_change_se_per_gait": se.tolist(),
            "setting": label, "timestep": rcfg.timestep, "iterations": rcfg.iterations,
            "ls_iterations": rcfg.ls_iterations, "substeps": rcfg.substeps,
            "mean_distance_per_gait_m": mean_per_gait.tolist(),
            "std_distance_per_gait_m": res["distance"].std(axis=1).tolist(),
            "rel_change_per_gait": rel.tolist(),
            "max_abs_rel_change": float(np.max(np.abs(rel))),
            "mean_distance_all_m": float(res["distance"].mean()),
            "rel_change_all": float(res["distance"].mean() / ref.mean() - 1.0),
            "invalid": res["invalid"], "fallen": res["fallen"],
            "us_per_ctrl_step": res["us_per_ctrl_step"], "compile_s": res["compile_s"], "run_s": res["run_s"],
        }
        rows.append(row)
        print(f"  {label:28s} mean/gait {np.round(mean_per_gait, 4).tolist()}  "
              f"max|rel| {row['max_abs_rel_change'] * 100:6.2f} %  {row['us_per_ctrl_step']:7.0f} us/step", flush=True)
    out.update({"gaits": names, "n_seeds": n_seeds, "noise_level": GAIT_NOISE, "duration_s": duration,
                "control_period_s": base.control_period,
                "reference": {"engine": reference, "timestep": ref_dt, "cone": base.cone, **DEFAULT_SOLVER},
                "rows": rows})
    return out


def native_timestep_reference(base, ref_dt, rcfg_roll, names, params, n_seeds, key) -> dict:
    """Same gaits and noise draws in native MuJoCo float64 at the reference setting (cross-check)."""
    rcfg = dataclasses.replace(base, timestep=ref_dt, **DEFAULT_SOLVER)
    m = robot.load_model(rcfg)
    keys = jax.random.split(key, n_seeds)  # as make_evaluate splits the key over variants
    dist = np.zeros((len(names), n_seeds))
    t0 = time.perf_counter()
    for i in range(len(names)):
        p_i = jax.tree.map(lambda x: x[i], params)
        for s in range(n_seeds):
            dist[i, s], _ = native_closed_loop(m, rcfg, rcfg_roll, p_i, GAIT_NOISE, keys[s])
    mean = dist.mean(axis=1)
    print(f"  {'native f64 reference':28s} mean/gait {np.round(mean, 4).tolist()} "
          f"std {np.round(dist.std(axis=1), 4).tolist()}", flush=True)
    return {"mean_distance_per_gait_m": mean.tolist(), "std_distance_per_gait_m": dist.std(axis=1).tolist(),
            "distance": dist.tolist(), "wall_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------------------- bounds
def corner_genomes(n_random: int, seed: int) -> tuple[list[str], np.ndarray]:
    """Physical 17-D genomes at corners of the Table 1/2 box, shape=(N, 17)."""
    g = genome.genome_spec(evolve_pid=True)
    lo, hi = g.lower, g.upper
    names = list(g.names)
    cpg_mask = np.array([n in genome.CPG_NAMES for n in names])
    alt = np.arange(g.size) % 2 == 0

    def pick(mask):  # upper where mask, lower elsewhere
        return np.where(mask, hi, lo)

    def with_(base, **kw):
        x = base.copy()
        for k, v in kw.items():
            x[names.index(k)] = v
        return x

    duties = {f"duty_{i}": 0.0 for i in range(1, 5)}
    duties_hi = {f"duty_{i}": 0.9 for i in range(1, 5)}
    offs_hi = {f"offset_{leg}_deg": 60.0 for leg in ("lf", "rf", "lh", "rh")}
    offs_lo = {f"offset_{leg}_deg": -60.0 for leg in ("lf", "rf", "lh", "rh")}
    mid = (lo + hi) / 2
    rows = {
        "all_lower": lo.copy(),
        "all_upper": hi.copy(),
        "cpg_upper_pid_lower": pick(cpg_mask),
        "cpg_lower_pid_upper": pick(~cpg_mask),
        "alternating_a": pick(alt),
        "alternating_b": pick(~alt),
        "duty0_omega10_mu1.56_kd0.06_kp1": with_(mid, omega=10.0, mu_front=1.56, mu_hind=1.56, kd=0.06, kp=1.0, **duties),
        "duty0.9_omega10_mu1.56_kd0.06_kp1": with_(mid, omega=10.0, mu_front=1.56, mu_hind=1.56, kd=0.06, kp=1.0, **duties_hi),
        "offsets+60_mu1.56_omega10_kd0.02": with_(hi, kd=0.02, **offs_hi),
        "offsets-60_mu1.56_omega10_kd0.06": with_(hi, kd=0.06, **offs_lo),
        "duty0_offsets+60_kd0.02_kp1": with_(hi, kd=0.02, kp=1.0, **duties, **offs_hi),
        "duty0.9_offsets-60_kd0.06_kp0.5": with_(lo, omega=10.0, kd=0.06, kp=0.5, **duties_hi, **offs_lo),
    }
    rng = np.random.default_rng(seed)
    for i in range(n_random):
        rows[f"random_corner_{i}"] = pick(rng.random(g.size) < 0.5)  # each coordinate at lower or upper, p = 1/2
    for x in rows.values():
        genome.validate_physical(g, x)
    return list(rows), np.stack(list(rows.values()))


BOUND_VARIANTS = (
    ("nominal", dict(hip_damping=0.15, noise_level=0.0, friction=1.0)),
    ("damp0.08_noise10%_mu0.3", dict(hip_damping=0.08, noise_level=0.10, friction=0.3)),
    ("damp0.25_noise10%_mu0.95", dict(hip_damping=0.25, noise_level=0.10, friction=0.95)),
    # mu = 0 exactly gives NaN in MJX (part "friction"); 1e-3 stands for the paper's frictionless phase.
    ("damp0.08_mu0.001", dict(hip_damping=0.08, noise_level=0.0, friction=1e-3)),
)


def decode_genomes(x_phys: np.ndarray, rcfg_roll: rollout.RolloutConfig) -> rollout.Params:
    g = genome.genome_spec(evolve_pid=True)

    def one(x):
        c, p = genome.decode(g, x, fixed_pid=genome.FIXED_PID, coupling=rcfg_roll.coupling, gamma=rcfg_roll.gamma)
        return rollout.Params(c, p)

    return jax.vmap(one)(jnp.asarray(x_phys, jnp.float32))


def part_bounds(rcfg: robot.RobotConfig, duration: float, n_random: int, seed: int) -> dict:
    rcfg_roll = rollout.RolloutConfig(duration=duration)
    names, x = corner_genomes(n_random, seed)
    params = decode_genomes(x, rcfg_roll)
    variants = robot.stack_variants([robot.make_variant(**kw) for _, kw in BOUND_VARIANTS])
    evaluate, model_b = build_evaluate(rcfg, rcfg_roll, variants)
    t0 = time.perf_counter()
    metrics, _ = evaluate(model_b, variants, params, jax.random.key(7))
    jax.block_until_ready(metrics)
    wall = time.perf_counter() - t0
    inv = np.asarray(metrics.invalid)
    fallen = np.asarray(metrics.fallen)
    dist = np.asarray(metrics.distance)
    kd = x[:, genome.genome_spec(True).names.index("kd")]
    return {
        "duration_s": duration, "genomes": names, "variants": [n for n, _ in BOUND_VARIANTS],
        "n_rollouts": int(inv.size), "invalid": int(inv.sum()), "fallen": int(fallen.sum()),
        "invalid_by_genome": inv.sum(axis=1).tolist(), "fallen_by_genome": fallen.sum(axis=1).tolist(),
        "distance_max_m": float(dist.max()), "min_up": float(np.asarray(metrics.min_up).min()),
        "kd_max": float(kd.max()), "wall_s_incl_compile": wall,
        "armature": rcfg.armature,
    }


def hip_inertia(rcfg: robot.RobotConfig) -> dict:
    """Leg inertia about a hip axis (kg m^2) from the compiled model, and Kd*dt/I at Table 2's Kd range."""
    m = robot.load_model(rcfg)
    jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, robot.HIP_JOINTS[0])
    body = m.jnt_bodyid[jid]
    axis = m.jnt_axis[jid] / np.linalg.norm(m.jnt_axis[jid])
    anchor = m.jnt_pos[jid]
    # The leg body has no children: its inertia about the axis through the joint anchor (parallel axis).
    r = m.body_ipos[body] - anchor
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, m.body_iquat[body])
    rot = rot.reshape(3, 3)
    i_body = rot @ np.diag(m.body_inertia[body]) @ rot.T
    r_perp = r - np.dot(r, axis) * axis
    i_axis = float(axis @ i_body @ axis + m.body_mass[body] * np.dot(r_perp, r_perp))
    arm = float(m.dof_armature[m.jnt_dofadr[jid]])
    dt = rcfg.control_period
    return {
        "leg_inertia_kgm2": i_axis, "armature_kgm2": arm,
        "kd_dt_over_I_no_armature": {str(kd): kd * dt / i_axis for kd in (0.02, 0.04, 0.06)},
        "kd_dt_over_I_with_armature": {str(kd): kd * dt / (i_axis + arm) for kd in (0.02, 0.04, 0.06)},
    }


# ------------------------------------------------------------------------------------------- main
def _print_parity(res):
    print(f"{'mjx':8s} {'T s':>5s} {'pos max m':>10s} {'pos fin m':>10s} {'ori max':>9s} {'ori fin':>9s} "
          f"{'hip max':>9s} {'hip fin':>9s} | {'travel m':>9s} {'tilt max':>9s} {'hip swing':>9s}")
    for r in res["rows"]:
        print(f"{r['mjx']:8s} {r['horizon_s']:5.2f} {r['torso_pos_max_m']:10.2e} {r['torso_pos_final_m']:10.2e} "
              f"{r['torso_ori_max_rad']:9.2e} {r['torso_ori_final_rad']:9.2e} {r['hip_max_rad']:9.2e} "
              f"{r['hip_final_rad']:9.2e} | {r['torso_travel_m']:9.4f} {r['torso_tilt_max_rad']:9.4f} "
              f"{r['hip_swing_max_rad']:9.3f}")


def _print_timestep(res):
    print(f"gaits {res['gaits']}, {res['n_seeds']} noise draws each, {res['duration_s']} s")
    print(f"{'setting':28s} {'mean dist m (per gait)':44s} {'max|rel| %':>10s} {'all rel %':>9s} "
          f"{'inv':>4s} {'us/step':>8s}")
    for r in res["rows"]:
        dists = " ".join(f"{d:.4f}" for d in r["mean_distance_per_gait_m"])
        print(f"{r['setting']:28s} {dists:44s} {r['max_abs_rel_change'] * 100:10.2f} "
              f"{r['rel_change_all'] * 100:9.2f} {r['invalid']:4d} {r['us_per_ctrl_step']:8.0f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", choices=("parity", "friction", "timestep", "bounds", "all"), default="all")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a RobotConfig field for every part, e.g. --set foot=sphere --set torso_contact=false")
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    ap.add_argument("--parity-horizons", default="0.2,0.5,1.0", help="s, comma separated")
    ap.add_argument("--closed-loop", action="store_true",
                    help="also compare the PID rollout against the same controller driving native MuJoCo")
    ap.add_argument("--closed-loop-duration", type=float, default=5.0)
    ap.add_argument("--candidates", default="0.002:4:8,0.002:8:8,0.0025:4:8,0.005:4:8",
                    help="dt:iterations:ls_iterations, comma separated")
    ap.add_argument("--ref-dt", type=float, default=0.0005, help="reference timestep (4x smaller than 0.002)")
    ap.add_argument("--duration", type=float, default=10.0, help="s, rollout length of the timestep study")
    ap.add_argument("--seeds", type=int, default=12, help="encoder-noise draws per gait")
    ap.add_argument("--random-gaits", type=int, default=2)
    ap.add_argument("--gait-seed", type=int, default=0)
    ap.add_argument("--native-ref", action="store_true", help="also run the reference in native MuJoCo")
    ap.add_argument("--reference", choices=("mjx", "native"), default="native",
                    help="engine of the reference setting (native: float64, cheap, allows many noise draws)")
    ap.add_argument("--bounds-duration", type=float, default=10.0)
    ap.add_argument("--random-corners", type=int, default=8)
    ap.add_argument("--armature", type=float, default=None, help="override RobotConfig.armature (bounds part)")
    args = ap.parse_args(argv)

    # MJX is what is validated here (against native MuJoCo); robot.backend=auto would be native on a CPU.
    base = robot.RobotConfig(backend="mjx", **dict(_parse_set(s) for s in args.set))
    out = {"machine": {"platform": platform.platform(), "processor": platform.processor(),
                       "jax": jax.__version__, "mujoco": mujoco.__version__, "backend": jax.default_backend()},
           "robot_config": dataclasses.asdict(base), "hip": hip_inertia(base)}
    print(f"RobotConfig: {dataclasses.asdict(base)}")
    print(f"hip: {out['hip']}")

    if args.part in ("parity", "all"):
        print("\n== parity: native MuJoCo (float64) vs MJX, open-loop sinusoidal hip torques ==")
        horizons = tuple(float(h) for h in args.parity_horizons.split(","))
        out["parity"] = part_parity(base, horizons)
        _print_parity(out["parity"])
        if args.closed_loop:
            out["closed_loop"] = part_closed_loop(base, args.closed_loop_duration)

    if args.part in ("friction", "all"):
        print("\n== low friction: open-loop torques, pyramidal vs elliptic cone, native and MJX ==")
        out["friction"] = part_friction(base, 1.0)
        print(f"{'cone':10s} {'mu':>7s} | {'native z range m':>20s} {'ok':>5s} | {'mjx z range m':>20s} {'ok':>5s}")
        for r in out["friction"]["rows"]:
            print(f"{r['cone']:10s} {r['friction']:7.0e} | {r['native_z_min_m']:9.3g} {r['native_z_max_m']:10.3g} "
                  f"{str(r['native_ok']):>5s} | {r['mjx_z_min_m']:9.3g} {r['mjx_z_max_m']:10.3g} {str(r['mjx_ok']):>5s}")

    if args.part in ("timestep", "all"):
        print("\n== timestep / solver: mean distance vs 4x smaller timestep with default solver ==")
        out["timestep"] = part_timestep(base, parse_candidates(args.candidates), args.ref_dt, args.duration,
                                        args.seeds, args.random_gaits, args.gait_seed, args.native_ref,
                                        args.reference)
        _print_timestep(out["timestep"])

    if args.part in ("bounds", "all"):
        rcfg = base if args.armature is None else dataclasses.replace(base, armature=args.armature)
        print(f"\n== bounds: corner genomes x extreme variants, {args.bounds_duration} s, armature {rcfg.armature} ==")
        out["bounds"] = part_bounds(rcfg, args.bounds_duration, args.random_corners, seed=0)
        b = out["bounds"]
        print(f"{len(b['genomes'])} genomes x {len(b['variants'])} variants = {b['n_rollouts']} rollouts: "
              f"invalid {b['invalid']}, fallen {b['fallen']}, max distance {b['distance_max_m']:.3f} m, "
              f"min up_z {b['min_up']:.3f}, wall {b['wall_s_incl_compile']:.1f} s (incl. compile)")
        for name, ni, nf in zip(b["genomes"], b["invalid_by_genome"], b["fallen_by_genome"]):
            if ni or nf:
                print(f"  {name}: invalid {ni}, fallen {nf}")

    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1))
        print(f"\nwrote {args.out}")


def part_closed_loop(rcfg: robot.RobotConfig, duration: float) -> dict:
    """PID + CPG: rollout.rollout (MJX float32) vs the same controller on native MuJoCo (float64), no noise."""
    rcfg_roll = rollout.RolloutConfig(duration=duration, trace_every=10)
    names, params = reference_gaits(1, 0, rcfg_roll)
    variants = robot.stack_variants([robot.make_variant(noise_level=0.0)])
    evaluate, model_b = build_evaluate(rcfg, rcfg_roll, variants)
    metrics, trace = evaluate(model_b, variants, params, jax.random.key(0))
    m = robot.load_model(rcfg)
    rows = []
    print(f"\n-- closed loop, {duration} s, no noise: distance MJX vs native, hip-angle difference --")
    for i, name in enumerate(names):
        p_i = jax.tree.map(lambda x: x[i], params)
        d_nat, q_nat = native_closed_loop(m, rcfg, rcfg_roll, p_i, 0.0, jax.random.key(0), trace_every=10)
        q_mjx = np.asarray(trace.q[i, 0])
        diff = np.abs(q_mjx - q_nat).max(axis=1)
        n1 = rcfg.steps(0.1)
        row = {"gait": name, "distance_mjx_m": float(metrics.distance[i, 0]), "distance_native_m": d_nat,
               "hip_diff_max_first_1s_rad": float(diff[:n1].max()), "hip_diff_max_rad": float(diff.max()),
               "hip_diff_rms_rad": float(np.sqrt(np.mean((q_mjx - q_nat) ** 2)))}
        rows.append(row)
        print(f"  {name:18s} dist mjx {row['distance_mjx_m']:.4f} native {d_nat:.4f} m | hip diff max(1 s) "
              f"{row['hip_diff_max_first_1s_rad']:.3f}, max {row['hip_diff_max_rad']:.3f}, "
              f"rms {row['hip_diff_rms_rad']:.3f} rad")
    return {"duration_s": duration, "rows": rows}


if __name__ == "__main__":
    main()
