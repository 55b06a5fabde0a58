"""The torque a gait's reference needs, and the best tracking any controller could reach under a limit.

For a CPG genome the reference theta_ref(t) of each hip (Eqs. 1-4, clipped to the joint range) is
integrated at the physics timestep, differentiated (central differences) and handed to MuJoCo's inverse
dynamics (``mj_inverse``) on the Fable model with its torso welded in place:

* ``swing``: the torso held 0.3 m up, no foot touches the floor: the torque of the leg alone
  (inertia + armature, hip damping, Coulomb friction), the least any gait on this reference needs.
  Per leg: the fraction of time |tau| exceeds each limit, RMS and peak (N m), and the damping's RMS.

**The tracking floor.** An ideal tracker: tau = clip(tau_id + Kp (theta_ref - q) + Kd (dtheta_ref - dq),
+-limit) recomputed at every physics step (no sampling, no noise, the swing model's exact inverse
dynamics as feed-forward; Kp = 20 N m/rad, Kd = 0.5 N m s/rad). Its RMSE after `rmse_start` s, for each
limit asked (one command's 1.56 N m, the overlapping Gazebo efforts' peak, none), is the scale of what
the limit costs this reference. It is not a strict lower bound: a controller that anticipates the
saturation can do better (the shipped cerebellum tracked one paper-scale winner at 0.185 rad where this
tracker gets 0.223, docs/fidelity.md §4). The share of time the reference needs more than the limit
(``swing``) is the hard fact: the leg cannot follow those accelerations.

* in ``swing`` (torso held up): the legs alone;
* in ``stance`` (the free robot on the floor, standing keyframe, nominal friction): the same tracker
  while the legs carry and push the body; the stiff PD supplies what the ground adds. With no limit its
  applied torque is what tracking on the ground takes (RMS, peak, share above each limit), and
  ``fallen`` says whether the torso flipped.

(MuJoCo's ``mj_inverse`` itself is not used for stance: with the torso welded at standing height the
soft contacts turn the prescribed foot accelerations into contact forces of 1e15 N m, measured; an
inverse-dynamics torque in stance is not defined without the body's motion, which the tracker supplies.)

Native MuJoCo (float64), stepped from Python at the physics rate: a measurement, not a rollout of the
batched study (`mjx_fable.rollout` is that).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_fable import robot
from mjx_fable.control import cpg

IDEAL_KP = 20.0  # N m/rad: a bandwidth of ~125 rad/s on the leg (inertia + armature 1.25e-3 kg m^2)
IDEAL_KD = 0.5  # N m s/rad: damping ratio ~1.6 there; stable at the 2 ms step (Kd dt / I = 0.8 < 2)
SWING_LIFT = 0.3  # m, the torso's height above standing in the swing model


def reference(params: cpg.CPGParams, duration: float, dt: float, r0: float,
              low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """theta_ref (T + 1, 4) rad at t = 0, dt, ..., T dt: the CPG integrated at dt, clipped to [low, high]."""
    n = int(round(duration / dt))
    p32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    state0 = cpg.init(p32, r0)

    def body(s, _):
        s, theta = cpg.step(p32, s, dt)
        return s, theta

    _, theta = jax.lax.scan(body, state0, None, length=n)
    theta0 = cpg.output(p32, state0)
    out = np.concatenate([np.asarray(theta0)[None], np.asarray(theta)]).astype(np.float64)
    return np.clip(out, low, high)


def welded_model(cfg: robot.RobotConfig, lifted: bool) -> mujoco.MjModel:
    """The Fable model with the torso welded at standing height (`lifted`: SWING_LIFT higher) and the hip
    motors unlimited (the callers clip)."""
    spec = robot.load_spec(cfg)
    spec.delete(spec.joint("root"))
    for key in list(spec.keys):
        spec.delete(key)
    pos = list(spec.body("torso").pos)
    pos[2] += SWING_LIFT if lifted else 0.0
    spec.body("torso").pos = pos
    for name in robot.HIP_JOINTS:
        spec.actuator(name).ctrlrange = [-1e6, 1e6]
    return spec.compile()


def derivatives(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference velocity and acceleration of q (T + 1, 4) at its inner samples (T - 1, 4)."""
    v = (q[2:] - q[:-2]) / (2 * dt)
    a = (q[2:] - 2 * q[1:-1] + q[:-2]) / (dt * dt)
    return v, a


def inverse_torque(m: mujoco.MjModel, q: np.ndarray, v: np.ndarray, a: np.ndarray, damping: float) -> np.ndarray:
    """Hip torques (T, 4) N m that produce q, v, a (T, 4) on the welded model `m` with hip damping `damping`."""
    m.dof_damping[:] = damping
    d = mujoco.MjData(m)
    out = np.empty_like(q)
    for t in range(q.shape[0]):
        d.qpos[:], d.qvel[:], d.qacc[:] = q[t], v[t], a[t]
        mujoco.mj_inverse(m, d)
        out[t] = d.qfrc_inverse
    return out


def ideal_tracking(m: mujoco.MjModel, q_ref: np.ndarray, v_ref: np.ndarray, tau_ff: np.ndarray, limit: float,
                   damping: float, skip: int, hips_qpos=None, hips_dof=None, qpos0=None) -> dict:
    """The ideal tracker (module docstring) held to `limit`: RMSE (4,) rad from sample `skip` on, the
    applied torques' RMS / peak (4,) and their share above each of `shares` N m, and whether the torso
    flipped. `m` is the swing model (hips are the whole state) or, with hip addresses and an initial
    qpos, the free robot on the floor."""
    m.dof_damping[np.arange(m.nv) if hips_dof is None else hips_dof] = damping
    d = mujoco.MjData(m)
    qa = slice(None) if hips_qpos is None else hips_qpos
    va = slice(None) if hips_dof is None else hips_dof
    if qpos0 is not None:
        d.qpos[:] = qpos0
    d.qpos[qa], d.qvel[va] = q_ref[0], v_ref[0]
    mujoco.mj_forward(m, d)
    n_t = q_ref.shape[0] - 1
    taus = np.empty((n_t, q_ref.shape[1]))
    sq = np.zeros(q_ref.shape[1])
    n = 0
    min_up = 1.0
    for t in range(n_t):
        tau = tau_ff[t] + IDEAL_KP * (q_ref[t] - d.qpos[qa]) + IDEAL_KD * (v_ref[t] - d.qvel[va])
        taus[t] = np.clip(tau, -limit, limit)
        d.ctrl[:] = taus[t]
        mujoco.mj_step(m, d)
        if t + 1 >= skip:
            sq += (q_ref[t + 1] - d.qpos[qa]) ** 2
            n += 1
        if hips_qpos is not None:
            min_up = min(min_up, 1.0 - 2.0 * (d.qpos[4] ** 2 + d.qpos[5] ** 2))
    legs = np.sqrt(sq / max(n, 1))
    return {"rmse": float(np.sqrt(np.mean(legs ** 2))), "rmse_legs": legs.tolist(), "taus": taus,
            "fallen": bool(min_up < 0.0)}


def _torque_stats(tau: np.ndarray, limits: dict[str, float]) -> dict:
    return {"rms": np.sqrt(np.mean(tau ** 2, axis=0)).tolist(), "peak": np.max(np.abs(tau), axis=0).tolist(),
            "above": {k: np.mean(np.abs(tau) > x + 1e-12, axis=0).tolist()
                      for k, x in limits.items() if not math.isinf(x)}}


def budget(cfg: robot.RobotConfig, params: cpg.CPGParams, duration: float, rmse_start: float,
           limits: dict[str, float], r0: float = 0.1, damping: float = robot.NOMINAL_DAMPING) -> dict:
    """The torque budget and tracking floors of one genome's reference (JSON-able; see the module).

    Args:
      cfg: the robot (its timestep is the sampling step; its damping is replaced by `damping`).
      params: the genome's CPG parameters (one genome, unbatched).
      duration: s of reference; rmse_start: s, where the floors' RMSE starts (the rollout's window).
      limits: name -> torque limit (N m; math.inf for none) of the ideal tracker and of the "above" shares.
    """
    dt = cfg.timestep
    swing = welded_model(cfg, lifted=True)
    ground = robot.load_model(cfg)
    for i in range(ground.nu):
        ground.actuator_ctrlrange[i] = (-1e6, 1e6)
    idx = robot.robot_index(ground)
    q = reference(params, duration, dt, r0, idx.joint_low, idx.joint_high)
    v, a = derivatives(q, dt)
    q = q[1:-1]
    tau_id = inverse_torque(swing, q, v, a, damping)
    out = {"duration_s": duration, "timestep_s": dt, "hip_damping": damping, "rmse_start_s": rmse_start,
           "legs": list(robot.LEGS), "limits": {k: (None if math.isinf(x) else x) for k, x in limits.items()},
           "swing": {**_torque_stats(tau_id, limits), "damping_rms": np.sqrt(np.mean((damping * v) ** 2, axis=0)).tolist()},
           "floor": {"swing": {}, "stance": {}}}
    skip = int(round(rmse_start / dt))
    for k, x in limits.items():
        r = ideal_tracking(swing, q, v, tau_id, x, damping, skip)
        out["floor"]["swing"][k] = {"rmse": r["rmse"], "rmse_legs": r["rmse_legs"]}
        r = ideal_tracking(ground, q, v, tau_id, x, damping, skip, idx.hip_qpos, idx.hip_dof, idx.key_qpos)
        out["floor"]["stance"][k] = {"rmse": r["rmse"], "rmse_legs": r["rmse_legs"], "fallen": r["fallen"]}
        if math.isinf(x):
            out["stance"] = _torque_stats(r["taus"], limits)
    return out
