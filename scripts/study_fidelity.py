"""Fidelity study (issue 12, parts 1 and 2; results in docs/decisions.md).

Two studies, each one jitted, vmapped `rollout.make_evaluate` call over (genomes x model variants):

* main:    Table 1's three genomes (initial; adapt-after-evo result with Table 2's result gains;
           adapt-in-evo result with the fixed gains) on the nominal robot (hip damping 0.15, ground
           friction 1), 120 s, under a list of robot configurations:
             - hip_convention nrp vs uniform (part 1),
             - under nrp: leg_inertial "sdf", hip_frictionloss 0.5 and 1.0, armature 0, and the SDF as
               written (sdf inertial + 1.0 N m hip friction) (part 2).
           The nrp and uniform baselines are also run at encoder noise 0.02 with a few noise seeds, to
           show how chaotic (float32) one noise-free number is.
           PID only: the cerebellum is not in the rollout yet, so "adapt-in-evo" here is its result CPG
           with the fixed PID, not the paper's adapt-in-evo controller.
* chatter: the armature question. Table 1's three CPGs with PID gains at Kd = 0.06 (Table 2's upper
           bound) and Kp, Ki at the four corners of Table 2's box, hip damping 0.08 (the paper's lowest),
           armature 0 vs 1e-3 (plus a positive control: no armature at hip damping 0.04, which the
           linear analysis below predicts to be unstable), 20 s with every control step traced: the fraction of control steps on
           which a hip's torque changes sign (a sampled loop past its stability limit alternates sign on
           nearly every step).

Plus (no simulation) the spectral radius of the linear sampled PD loop of one hip, I q'' + b q' = tau with
tau held over the control period, for the leg inertias, dampings and armatures in question.

Models that differ in static parameters (hip axis, leg inertial, friction loss, armature, damping) are
batched like robot.batch_model batches variants: every mjx.Model leaf that differs between the compiled
models gets a leading axis and in_axes 0, the rest are shared.

Usage:
    python scripts/study_fidelity.py --out results/fidelity.json
    python scripts/study_fidelity.py --duration 2 --chatter-duration 1 --seeds 1   # smoke test
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

import mjx_fable  # noqa: F401  (first: quiet mjx import, jaxlib XLA:CPU workaround)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_fable import genome, robot, rollout

GENOMES = {
    "initial": dict(genome.INITIAL),  # Table 1 initial (mu_front clipped to 1.56) + Table 2 initial gains
    "after_evo": dict(genome.TABLE1_RESULTS["adapt_after_evo"]),  # Table 2 result gains
    "in_evo": dict(genome.TABLE1_RESULTS["adapt_in_evo"]),  # fixed gains 0.81 / 0.005 / 0.040, PID only
}

NOMINAL_DAMPING = 0.15  # N m s/rad, the MJCF's hip damping (the nominal robot)
CHATTER_DAMPING = 0.08  # N m s/rad, the paper's lowest hip damping (least damped loop)
CHATTER_KD = 0.06  # N m s/rad, Table 2's upper bound
CONTROL_DAMPING = 0.005  # N m s/rad, far below the paper's range: the linear sampled loop is unstable there
NOISE = 0.02  # encoder noise of the spread runs, fraction of the signal

BASE = robot.RobotConfig(hip_convention="nrp", leg_inertial="offset", hip_frictionloss=0.1, armature=1e-3,
                         backend="mjx")  # the studies of docs/decisions.md ran on MJX
# (name, RobotConfig) of the main study; the first two are part 1, the rest part 2 (all nrp).
MAIN_CONFIGS = (
    ("nrp", BASE),
    ("uniform", dataclasses.replace(BASE, hip_convention="uniform")),
    ("sdf_inertial", dataclasses.replace(BASE, leg_inertial="sdf")),
    ("fric_0.5", dataclasses.replace(BASE, hip_frictionloss=0.5)),
    ("fric_1.0", dataclasses.replace(BASE, hip_frictionloss=1.0)),
    ("armature_0", dataclasses.replace(BASE, armature=0.0)),
    ("sdf_as_written", dataclasses.replace(BASE, leg_inertial="sdf", hip_frictionloss=1.0)),
    # The SDF's inertial and armature together (the chosen defaults are sdf_inertial: docs/decisions.md).
    ("sdf_armature_0", dataclasses.replace(BASE, leg_inertial="sdf", armature=0.0)),
)
SPREAD_CONFIGS = ("nrp", "uniform", "sdf_inertial", "sdf_armature_0")  # also run at NOISE with --seeds noise draws


def genome_params(names: list[str], rcfg_roll: rollout.RolloutConfig, pid_override=None) -> rollout.Params:
    """Stacked Params of GENOMES[name] (17-D: CPG + PID), optionally with other PID gains."""
    g17 = genome.genome_spec(evolve_pid=True)
    out = []
    for name in names:
        d = dict(GENOMES[name])
        if pid_override is not None:
            d.update(pid_override)
        x = jnp.asarray(genome.from_dict(g17, d), jnp.float32)
        c, p = genome.decode(g17, x, fixed_pid=genome.FIXED_PID, coupling=rcfg_roll.coupling, gamma=rcfg_roll.gamma)
        out.append(rollout.Params(c, p))
    return jax.tree.map(lambda *xs: jnp.stack(xs), *out)


def compile_model(cfg: robot.RobotConfig, hip_damping: float) -> mujoco.MjModel:
    m = robot.load_model(cfg)
    m.dof_damping[robot.robot_index(m).hip_dof] = hip_damping
    return m


def stack_models(models: list[mujoco.MjModel]) -> tuple[mjx.Model, mjx.Model]:
    """One mjx.Model batched over `models` and its in_axes: leaves that differ get axis 0.

    MJX keeps some integer flags as static (hashed) numpy arrays, which cannot carry a batch axis. The one
    that differs here is body_sameframe: the "sdf" leg inertial sits at the body origin (flag 1, "same
    frame") where the offset one does not (flag 3, "same orientation"). Where the models disagree the flag
    is set to 0 (no shortcut, the general computation), which is exact for every model.
    """
    sameframe = np.stack([m.body_sameframe for m in models])
    differs = np.any(sameframe != sameframe[0], axis=0)
    for m in models:
        m.body_sameframe[differs] = 0
    mxs = [mjx.put_model(m) for m in models]
    flat = [jax.tree_util.tree_flatten(mx) for mx in mxs]
    treedef = flat[0][1]
    if any(f[1] != treedef for f in flat[1:]):
        raise ValueError("stack_models: the models differ in structure (e.g. a friction loss switched off)")
    leaves, axes = [], []
    for col in zip(*(f[0] for f in flat)):
        same = all(np.array_equal(np.asarray(col[0]), np.asarray(c)) for c in col[1:])
        leaves.append(col[0] if same else jnp.stack([jnp.asarray(c) for c in col]))
        axes.append(None if same else 0)
    return jax.tree_util.tree_unflatten(treedef, leaves), jax.tree_util.tree_unflatten(treedef, axes)


def sampled_pd_radius(inertia: float, damping: float, kp: float, kd: float, dt: float) -> float:
    """Spectral radius of one hip's sampled PD loop (> 1: unstable, a negative pole alternates sign).

    Plant I q'' + b q' = tau, tau held constant over dt (exact zero-order-hold discretisation); controller
    tau_k = -Kp q_k - Kd (q_k - q_{k-1}) / dt, as control/pid.py (the slow integral term is left out). State
    (q, v, q_prev). With b = 0 this is the Kd dt / I < 2 rule; with the hip damping the velocity settles
    within I / b, and the rule no longer applies.
    """
    from scipy.linalg import expm

    a = np.array([[0.0, 1.0], [0.0, -damping / inertia]])
    bvec = np.array([[0.0], [1.0 / inertia]])
    zoh = expm(np.block([[a, bvec], [np.zeros((1, 3))]]) * dt)
    ad, bd = zoh[:2, :2], zoh[:2, 2:]
    gain = np.array([[-(kp + kd / dt), 0.0, kd / dt]])
    f = np.zeros((3, 3))
    f[:2, :2] = ad
    f[:2, :] += bd @ gain
    f[2, 0] = 1.0
    return float(np.max(np.abs(np.linalg.eigvals(f))))


def run_poles() -> list[dict]:
    """sampled_pd_radius at Kd = 0.06 (and 0.02, 0.04), Kp at Table 2's bounds, over I, b and armature."""
    legs = {"offset": 1.37e-4, "sdf": robot.SDF_LEG_IYY}  # kg m^2 about the hip (tests/test_robot.py)
    rows = []
    for leg, i_leg in legs.items():
        for arm in (0.0, 1e-3):
            for b in (0.0, CONTROL_DAMPING, 0.02, CHATTER_DAMPING, NOMINAL_DAMPING, 0.25):
                for kd in (0.02, 0.04, CHATTER_KD):
                    r = max(sampled_pd_radius(i_leg + arm, b, kp, kd, 0.01) for kp in genome.BOUNDS["kp"])
                    rows.append({"leg_inertial": leg, "armature": arm, "hip_damping": b, "kd": kd,
                                 "inertia": i_leg + arm, "kd_dt_over_I": kd * 0.01 / (i_leg + arm),
                                 "inertia_over_damping_s": (i_leg + arm) / b if b else None,
                                 "spectral_radius": r})
    return rows


def print_poles(rows: list[dict]) -> None:
    print("\n== linear sampled PD loop, dt 10 ms, worst of Kp 0.5 / 1.0: spectral radius (>1 unstable)")
    print(f"{'leg':6s} {'armature':>8s} {'b':>6s} {'I/b ms':>7s} " + " ".join(f"Kd={kd:<5g}" for kd in (0.02, 0.04, 0.06)))
    keys = sorted({(r["leg_inertial"], r["armature"], r["hip_damping"]) for r in rows})
    for leg, arm, b in keys:
        rs = [r for r in rows if (r["leg_inertial"], r["armature"], r["hip_damping"]) == (leg, arm, b)]
        tau = rs[0]["inertia_over_damping_s"]
        print(f"{leg:6s} {arm:8.0e} {b:6.3f} {('%.2f' % (1e3 * tau)) if tau else '-':>7s} "
              + " ".join(f"{r['spectral_radius']:8.3f}" for r in rs))


def sign_flips(torque: np.ndarray) -> np.ndarray:
    """Fraction of control steps on which a hip's torque changes sign; torque (..., N, 4) -> (...)."""
    s = np.sign(torque)
    flips = (s[..., 1:, :] * s[..., :-1, :]) < 0
    return flips.mean(axis=(-2, -1))


def standing_offsets(cfg: robot.RobotConfig, names: list[str]) -> dict:
    """Foot x minus hip x (m, +x forward) with each hip at its genome's CPG offset, by kinematics."""
    m = robot.load_model(cfg)
    d = mujoco.MjData(m)
    idx = robot.robot_index(m)
    feet = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f) for f in robot.FEET]
    legs = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_leg") for leg in robot.LEGS]
    out = {}
    for name in names:
        offs = np.radians([GENOMES[name][f"offset_{leg}_deg"] for leg in robot.LEGS])
        mujoco.mj_resetDataKeyframe(m, d, 0)
        d.qpos[idx.hip_qpos] = offs
        mujoco.mj_kinematics(m, d)
        out[name] = (d.geom_xpos[feet, 0] - d.xpos[legs, 0]).tolist()
    return out


def run_main(args) -> dict:
    names = list(GENOMES)
    rcfg_roll = rollout.RolloutConfig(duration=args.duration, trace_every=1)
    rows = []  # (config name, noise level, seed)
    models = []
    cfg_by_name = dict(MAIN_CONFIGS)
    chosen = args.configs.split(",") if args.configs else list(cfg_by_name)
    unknown = [c for c in chosen if c not in cfg_by_name]
    if unknown:
        raise SystemExit(f"--configs: unknown {unknown}; known {list(cfg_by_name)}")
    for cname, cfg in MAIN_CONFIGS:
        if cname not in chosen:
            continue
        rows.append((cname, 0.0, 0))
        models.append(compile_model(cfg, NOMINAL_DAMPING))
    for cname in (c for c in SPREAD_CONFIGS if c in chosen):
        for s in range(args.seeds):
            rows.append((cname, NOISE, s))
            models.append(compile_model(cfg_by_name[cname], NOMINAL_DAMPING))
    model_b, in_axes = stack_models(models)
    variants = robot.stack_variants([robot.make_variant(NOMINAL_DAMPING, noise, 1.0) for _, noise, _ in rows])
    spec = rollout.for_call(rollout.make_spec(BASE, rcfg_roll, models[0]), len(rows) * len(names))
    params = genome_params(names, rcfg_roll)
    evaluate = rollout.make_evaluate(spec, in_axes)
    t0 = time.perf_counter()
    metrics, trace = evaluate(model_b, variants, params, jax.random.key(args.seed))
    metrics, trace = jax.block_until_ready((metrics, trace))
    wall = time.perf_counter() - t0
    metrics = jax.tree.map(np.asarray, metrics)
    xy = np.asarray(trace.xy)  # (P, V, N, 2); the rollout starts at xy = (0, 0)
    flips = sign_flips(np.asarray(trace.torque))
    sat = np.mean(np.abs(np.asarray(trace.torque)) >= robot.MOTOR_LIMIT - 1e-6, axis=(-2, -1))
    results = []
    for p, gname in enumerate(names):
        for v, (cname, noise, seed) in enumerate(rows):
            results.append({
                "genome": gname, "config": cname, "noise_level": noise, "seed": seed,
                "distance_m": float(metrics.distance[p, v]), "forward_m": float(metrics.forward[p, v]),
                "lateral_m": float(xy[p, v, -1, 1]), "rmse_rad": float(metrics.rmse[p, v]),
                "rmse_legs_rad": metrics.rmse_legs[p, v].tolist(),
                "mean_abs_torque_nm": float(metrics.mean_abs_torque[p, v]),
                "torque_sign_flips": float(flips[p, v]), "torque_saturated": float(sat[p, v]),
                "fallen": bool(metrics.fallen[p, v]), "invalid": bool(metrics.invalid[p, v]),
            })
    posture = {c: standing_offsets(cfg_by_name[c], names) for c in ("nrp", "uniform")}
    return {"duration_s": args.duration, "wall_s": wall, "n_rollouts": len(names) * len(rows),
            "rows": results, "standing_foot_dx_m": posture}


def run_chatter(args) -> dict:
    names = list(GENOMES)
    rcfg_roll = rollout.RolloutConfig(duration=args.chatter_duration, trace_every=1)
    corners = [(kp, ki) for kp in genome.BOUNDS["kp"] for ki in genome.BOUNDS["ki"]]
    labels, params = [], []
    for kp, ki in corners:
        labels += [(g, kp, ki) for g in names]
        params.append(genome_params(names, rcfg_roll, dict(kp=kp, ki=ki, kd=CHATTER_KD)))
    params = jax.tree.map(lambda *xs: jnp.concatenate(xs), *params)
    # (armature, hip damping): the two of the question, and a positive control that `sampled_pd_radius`
    # predicts to be unstable (no armature, b = 0.005: spectral radius 1.4), to show the metric sees chatter.
    cases = ((0.0, CHATTER_DAMPING), (1e-3, CHATTER_DAMPING), (0.0, CONTROL_DAMPING))
    models = [compile_model(dataclasses.replace(BASE, armature=a), b) for a, b in cases]
    model_b, in_axes = stack_models(models)
    variants = robot.stack_variants([robot.make_variant(b, 0.0, 1.0) for _, b in cases])
    spec = rollout.for_call(rollout.make_spec(BASE, rcfg_roll, models[0]), len(cases))
    t0 = time.perf_counter()
    metrics, trace = jax.block_until_ready(
        rollout.make_evaluate(spec, in_axes)(model_b, variants, params, jax.random.key(args.seed)))
    wall = time.perf_counter() - t0
    flips = sign_flips(np.asarray(trace.torque))
    rows = []
    for p, (g, kp, ki) in enumerate(labels):
        for v, (a, b) in enumerate(cases):
            rows.append({"genome": g, "kp": kp, "ki": ki, "kd": CHATTER_KD, "armature": a,
                         "hip_damping": b, "torque_sign_flips": float(flips[p, v]),
                         "rmse_rad": float(metrics.rmse[p, v]), "distance_m": float(metrics.distance[p, v]),
                         "invalid": bool(metrics.invalid[p, v])})
    return {"duration_s": args.chatter_duration, "wall_s": wall, "rows": rows}


def print_main(res: dict) -> None:
    print(f"\n== main study: {res['duration_s']} s, {res['n_rollouts']} rollouts in one call, {res['wall_s']:.0f} s wall")
    print("standing posture, foot x - hip x (cm; lf rf lh rh, + = forward):")
    for conv, d in res["standing_foot_dx_m"].items():
        for g, dx in d.items():
            print(f"  {conv:8s} {g:10s} " + " ".join(f"{100 * x:+6.1f}" for x in dx))
    print(f"{'config':15s} {'genome':10s} {'noise':>5s} {'seed':>4s} {'dist m':>7s} {'fwd m':>7s} {'lat m':>7s} "
          f"{'rmse':>6s} {'|tau|':>6s} {'flips':>6s} {'sat':>5s} fallen")
    for r in res["rows"]:
        print(f"{r['config']:15s} {r['genome']:10s} {r['noise_level']:5.2f} {r['seed']:4d} {r['distance_m']:7.3f} "
              f"{r['forward_m']:+7.3f} {r['lateral_m']:+7.3f} {r['rmse_rad']:6.3f} {r['mean_abs_torque_nm']:6.3f} "
              f"{r['torque_sign_flips']:6.3f} {r['torque_saturated']:5.2f} {r['fallen']}")


def print_chatter(res: dict) -> None:
    print(f"\n== chatter: {res['duration_s']} s, Kd {CHATTER_KD}, {res['wall_s']:.0f} s wall")
    print(f"{'genome':10s} {'kp':>4s} {'ki':>6s} {'armature':>8s} {'damping':>7s} {'flips':>6s} {'rmse':>6s} {'dist m':>7s}")
    for r in res["rows"]:
        print(f"{r['genome']:10s} {r['kp']:4.2f} {r['ki']:6.3f} {r['armature']:8.0e} {r['hip_damping']:7.2f} "
              f"{r['torque_sign_flips']:6.3f} {r['rmse_rad']:6.3f} {r['distance_m']:7.3f}")
    for a, b in sorted({(r["armature"], r["hip_damping"]) for r in res["rows"]}):
        f = [r["torque_sign_flips"] for r in res["rows"] if (r["armature"], r["hip_damping"]) == (a, b)]
        print(f"armature {a:g}, damping {b:g}: sign flips mean {np.mean(f):.4f}, min {np.min(f):.4f}, max {np.max(f):.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("all", "main", "chatter", "poles"), default="all")
    ap.add_argument("--duration", type=float, default=120.0, help="s, main study")
    ap.add_argument("--chatter-duration", type=float, default=20.0, help="s, chatter study")
    ap.add_argument("--seeds", type=int, default=3, help=f"noise draws at noise {NOISE} for the spread runs")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--configs", default="", help="comma list of main-study configs (default: all)")
    ap.add_argument("--out", type=Path, default=None, help="JSON file to write")
    args = ap.parse_args()
    out = {"machine": f"{platform.node()} {platform.processor() or platform.machine()}, "
                      f"jax {jax.__version__} ({jax.default_backend()}), mujoco {mujoco.__version__}",
           "genomes": GENOMES}
    out["poles"] = run_poles()
    print_poles(out["poles"])
    if args.part in ("all", "chatter"):
        out["chatter"] = run_chatter(args)
        print_chatter(out["chatter"])
    if args.part in ("all", "main"):
        out["main"] = run_main(args)
        print_main(out["main"])
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
