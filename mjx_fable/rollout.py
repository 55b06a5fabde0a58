"""One robot, one parameter set: CPG -> encoder -> controller -> torque -> MJX physics, as one `lax.scan`.

The rollout is written for a single robot; `evaluate` batches it with `vmap` over individuals and over
variants under one `jit` (docs/architecture.md). Metrics stream in the scan carry; traces are kept
only on request, decimated.

Per control step k (period dt_c, `substeps` physics steps of `timestep` each):

    theta_ref = clip(CPG step, joint range)                         (control/cpg.py, Eqs. 1-4)
    q_meas    = q + noise_level * |q| * eps,  eps ~ N(0, 1) fresh     (encoder, "% of the signal")
    torque    = controller(theta_ref, q_meas)                        (mjx_fable.control: `pid` is
                clip(u_fb, +-1.56 N m); `pid+cerebellum` is Eq. 10, clip(u_fb + u_lwpr + u_pl))
    physics   = one control step of the physics engine (mjx_fable.physics: substeps x mjx.step, or
                the same substeps in native MuJoCo) with the torque, friction from the variant's schedule

The controller is chosen by name (`RolloutConfig.controller`) and reached only through
`control.Controller`; its state is created afresh in every rollout, so a cerebellum learns from
zero in every evaluation, as in the paper. The physics engine is chosen by name (`robot.backend`,
resolved per call) and reached only through `physics.Engine`.

Contribution ratios (the paper's Fig. 5B/F, which does not define them further): the share of module
i in {fb, lwpr, pl} is sum |u_i| / sum_j |u_j|, sums over the four legs and the steps of an interval
(the whole run, the RMSE window, or one trace record's block of `trace_every` steps).
"""


import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_fable import actuator, physics, robot
from mjx_fable import control
from mjx_fable.control import cerebellum, cpg, pid

# Any velocity component (m/s or rad/s, free joint included) above this, or a non-finite state,
# marks a rollout as exploded.
EXPLODED_QVEL = 1e3
# The longest rollout any command accepts (rollout.duration, the study's durations, render --seconds,
# bench's horizons): one hour of simulated walking, 30 times the paper's longest test. Control steps are
# counted in int32 (the scan's k); a bound far below its overflow keeps every count exact and a typo
# (1e8 s) from running for days.
MAX_DURATION = 3600.0  # s


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static rollout settings. Times in seconds.

    duration: length of a rollout. window_start/window_end: the time window over which the distance is
    measured (the paper uses the whole run as fitness and 30-50 s in the tests; window_end=None means
    duration). trace_every: record a decimated trace every this many control steps (0 = no trace).
    cpg_r0: initial CPG radius (rad); coupling and gamma: CPG constants (Eqs. 1-2).
    controller: "pid" or "pid+cerebellum" (control.CONTROLLERS).
    rmse_window_start: the tracking RMSE is also measured from this time to the end, i.e. after the
    cerebellum has learnt (the paper's figures settle after ~20 s); None means min(20 s, duration / 2).
    """

    duration: float = 120.0
    window_start: float = 0.0
    window_end: float | None = None
    trace_every: int = 0
    cpg_r0: float = 0.1
    coupling: float = 5.0
    gamma: float = 4.0
    controller: str = "pid"
    rmse_window_start: float | None = None

    def __post_init__(self):
        def bad(key, msg):
            raise ValueError(f"rollout.{key}: {msg}")

        if not 0 < self.duration <= MAX_DURATION:
            bad("duration", f"must lie in (0, {MAX_DURATION:g}] s (rollout.MAX_DURATION), got {self.duration}")
        end = self.duration if self.window_end is None else self.window_end
        if not 0.0 <= self.window_start < end:
            bad("window_start", f"must lie in [0, window_end={end}), got {self.window_start}")
        if end > self.duration + 1e-9:
            bad("window_end", f"must be <= duration={self.duration}, got {end}")
        if self.trace_every < 0:
            bad("trace_every", f"must be >= 0, got {self.trace_every}")
        if not self.cpg_r0 > 0:
            bad("cpg_r0", f"must be > 0 (r = 0 is a fixed point of Eq. 1), got {self.cpg_r0}")
        if self.coupling < 0:
            bad("coupling", f"must be >= 0, got {self.coupling}")
        if not self.gamma > 0:
            bad("gamma", f"must be > 0, got {self.gamma}")
        if self.controller not in control.CONTROLLERS:
            bad("controller", f"must be one of {sorted(control.CONTROLLERS)}, got {self.controller!r}")
        if self.rmse_window_start is not None and not 0.0 <= self.rmse_window_start < self.duration:
            bad("rmse_window_start", f"must lie in [0, duration={self.duration}), got {self.rmse_window_start}")

    @property
    def rmse_start(self) -> float:
        """Start of the RMSE window, s (the default resolved; the spec rounds it to a whole control step)."""
        if self.rmse_window_start is None:
            return min(20.0, 0.5 * self.duration)
        return self.rmse_window_start


class Params(NamedTuple):
    """What an individual brings: the CPG and the PID gains (a batchable pytree), and optionally its
    own cerebellum hyper-parameters (`cerebellum.hyper`; None: the config's), for ablation grids."""

    cpg: cpg.CPGParams
    pid: pid.PIDParams
    cerebellum: Any = None  # cerebellum.Hyper | None


class Metrics(NamedTuple):
    """Per-rollout results (scalars unless noted)."""

    distance: jax.Array  # m, |xy displacement| of the torso over the window
    forward: jax.Array  # m, x displacement of the torso over the window
    distance_until_fall: jax.Array  # m, |xy displacement| over the window up to the step the torso first
    # flipped (= distance if it never did; 0 if it flipped before the window): evolve.fitness_fall
    rmse: jax.Array  # rad, tracking RMSE of all hips over the whole run (true angle vs reference)
    rmse_legs: jax.Array  # shape=(4,), rad
    rmse_window: jax.Array  # rad, tracking RMSE of all hips from rollout.rmse_window_start to the end
    share: jax.Array  # shape=(3,): contribution ratios of u_fb, u_lwpr, u_pl over the whole run
    share_window: jax.Array  # shape=(3,): the same over the RMSE window
    n_rfs_max: jax.Array  # shape=(4,), int32: most receptive fields a leg had (0 under `pid`)
    n_overflow: jax.Array  # shape=(4,), int32, per leg: updates that wanted a new field while all K slots were full
    mean_abs_torque: jax.Array  # N m, mean |command| over hips and time
    max_abs_u_pl: jax.Array  # N m, largest |u_pl| of any hip at any step (0 under `pid`)
    max_abs_applied: jax.Array  # N m, largest |torque applied| at any substep (robot.actuator)
    min_up: jax.Array  # lowest z-component of the torso's up axis (< 0: flipped)
    fallen: jax.Array  # bool, the torso flipped at some point
    invalid: jax.Array  # bool, non-finite or exploded state


class Trace(NamedTuple):
    """Decimated time series, leading axis = records."""

    t: jax.Array  # s
    theta_ref: jax.Array  # (N, 4) rad
    q: jax.Array  # (N, 4) rad, true hip angle
    torque: jax.Array  # (N, 4) N m, the command sent (clipped to the motor limit)
    applied: jax.Array  # (N, 4) N m, the torque applied, averaged over the step's substeps (robot.actuator)
    u_fb: jax.Array  # (N, 4) N m
    u_lwpr: jax.Array  # (N, 4) N m, Eq. 7 (zeros under `pid`)
    u_pl: jax.Array  # (N, 4) N m, Eq. 8 (zeros under `pid`)
    share: jax.Array  # (N, 3) contribution ratios of u_fb, u_lwpr, u_pl over each record's block
    n_rfs: jax.Array  # (N, 4) int32, receptive fields per leg (zeros under `pid`)
    com_z: jax.Array  # (N,) m, torso height
    com_vz: jax.Array  # (N,) m/s, torso vertical speed
    friction: jax.Array  # (N,) ground friction in force (as written into MJX, i.e. floored)
    xy: jax.Array  # (N, 2) m, torso position in the plane
    qpos: jax.Array  # (N, nq) the whole generalised position after the step (replayed by mjx_fable.render)


class _Acc(NamedTuple):
    xy_start: jax.Array
    xy_end: jax.Array
    xy_fall: jax.Array  # torso xy when it first flipped (or at the window's end, whichever came first)
    fell_at: jax.Array  # int32: control steps done when the torso first flipped (n_steps + 1: never)
    sq_err: jax.Array  # (4,)
    sq_err_win: jax.Array  # (4,), over the RMSE window
    abs_u: jax.Array  # (3,) sum of |u_fb|, |u_lwpr|, |u_pl| over legs and steps
    abs_u_win: jax.Array  # (3,), over the RMSE window
    abs_u_block: jax.Array  # (3,), since the last trace record
    abs_torque: jax.Array
    max_u_pl: jax.Array
    max_applied: jax.Array
    min_up: jax.Array
    n_rfs_max: jax.Array  # (4,) int32
    n_overflow: jax.Array  # (4,) int32
    invalid: jax.Array


def for_call(spec: "RolloutSpec", batch: int, sharded: bool = False) -> "RolloutSpec":
    """`spec` for one call of `batch` rollouts: the engine chosen once (physics.choose; a spec already
    resolved keeps its engine) and the initial state on the device that engine runs on. This is the one
    place "auto" is resolved: the rollout and the evaluators take a resolved spec and never choose again.
    The choice is the returned spec's `backend`, for the caller to record (evolve.Result.physics,
    experiments.Rollouts.physics). Run the call inside `physics.device(spec.backend)` with its inputs
    `physics.to_device`d."""
    backend = physics.choose(spec.backend, batch, sharded)
    return dataclasses.replace(spec, backend=backend, data0=physics.to_device(backend, spec.data0))


class _Carry(NamedTuple):
    data: Any  # the engine's physics state (physics.Engine): has qpos, qvel
    cpg: cpg.CPGState
    ctrl: Any  # the controller's own state (control.Controller.init)
    sent: jax.Array  # (J, 4) the last J commands, newest first (actuator.step)
    acc: _Acc
    k: jax.Array  # control steps done


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Everything static a rollout needs: sizes, indices and the initial state, built once."""

    robot_cfg: robot.RobotConfig
    cfg: RolloutConfig
    index: robot.RobotIndex
    data0: mjx.Data
    controller: control.Controller
    backend: str = "mjx"  # an engine's name, or "auto" until `for_call` resolves it
    engines: Any = None  # {name: physics.Engine} for every engine `backend` may resolve to

    @property
    def engine(self) -> physics.Engine:
        """The physics engine of a resolved spec (`for_call`)."""
        if self.backend not in (self.engines or {}):
            raise ValueError(f"rollout spec: no {self.backend!r} physics engine (built for "
                             f"{sorted(self.engines or {})}); resolve auto with rollout.for_call(spec, batch) first")
        return self.engines[self.backend]

    @property
    def n_steps(self) -> int:
        return self.robot_cfg.steps(self.cfg.duration)

    @property
    def window(self) -> tuple[int, int]:
        end = self.cfg.duration if self.cfg.window_end is None else self.cfg.window_end
        return self.robot_cfg.steps(self.cfg.window_start), self.robot_cfg.steps(end)

    @property
    def rmse_window_start(self) -> int:
        """First control step (0-based) whose tracking error enters `Metrics.rmse_window`."""
        return self.robot_cfg.steps(self.cfg.rmse_start)

    @property
    def block(self) -> int:
        """Control steps between trace records (the whole run when no trace is kept)."""
        return self.cfg.trace_every if self.cfg.trace_every else self.n_steps


def make_spec(
    robot_cfg: robot.RobotConfig,
    cfg: RolloutConfig,
    m: mujoco.MjModel,
    cerebellum_cfg: cerebellum.CerebellumConfig = cerebellum.CerebellumConfig(),
) -> RolloutSpec:
    """Build the static rollout description for model `m` (compiled with `robot_cfg`); the controller
    named by `cfg.controller` reads `cerebellum_cfg` if it has a cerebellum."""
    spec_n = robot_cfg.steps(cfg.duration)
    if spec_n < 1:
        raise ValueError(f"rollout.duration={cfg.duration} is shorter than one control period")
    if cfg.trace_every and spec_n % cfg.trace_every:
        raise ValueError(
            f"rollout.trace_every={cfg.trace_every} must divide the number of control steps ({spec_n})"
        )
    if robot_cfg.steps(cfg.rmse_start) >= spec_n:
        raise ValueError(f"rollout.rmse_window_start={cfg.rmse_start} leaves no control step before the end")
    index = robot.robot_index(m)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    data0 = physics.put_data(m, d)
    if jax.config.jax_enable_x64:
        # Under x64 (parity tests) mjx.step returns int64 contact indices where put_data made int32;
        # give the scan carry the step's own dtypes from the start.
        out = jax.eval_shape(mjx.step, physics.put_model(m), data0)
        data0 = jax.tree.map(lambda a, o: jnp.asarray(a, o.dtype), data0, out)
    backend = robot_cfg.backend
    return RolloutSpec(robot_cfg=robot_cfg, cfg=cfg, index=index, data0=data0,
                       controller=control.make(cfg.controller, cerebellum_cfg),
                       backend=backend, engines=physics.build(backend, m, index, robot_cfg.substeps, data0))


def _share(abs_u: jax.Array) -> jax.Array:
    """Contribution ratios (3,) from summed |u_fb|, |u_lwpr|, |u_pl| (3,); zeros if all are zero."""
    total = jnp.sum(abs_u)
    return abs_u / jnp.where(total > 0.0, total, 1.0)


def _up_z(qpos: jax.Array) -> jax.Array:
    """z-component of the torso's up axis from the free joint's quaternion (w, x, y, z)."""
    qx, qy = qpos[4], qpos[5]
    return 1.0 - 2.0 * (qx * qx + qy * qy)


class _Decision(NamedTuple):
    """One control step up to the physics: what the CPG and the controller decided, and what the engine
    is handed (the carry's parts before the physics, and the inputs of the step's records)."""

    cpg: cpg.CPGState
    ctrl: Any
    sent: jax.Array  # (J, 4) the commands in flight after this one (actuator.step)
    t: jax.Array  # s, the step's start
    theta_ref: jax.Array  # (4,) rad
    out: control.ControlOutput
    applied: jax.Array  # (substeps, 4) N m, the torque applied at each substep
    u: jax.Array  # what the engine steps with: the command (4,) held, or `applied` (robot.actuator)
    friction: jax.Array  # the ground friction in force during the step (floored)


def _start(spec: RolloutSpec, params: Params, data0: Any) -> _Carry:
    """The carry before the first control step, from the engine's initial state `data0`."""
    dtype = spec.data0.qpos.dtype  # float32 by default; float64 when the model was put under x64
    zeros3 = jnp.zeros(3, dtype)
    return _Carry(
        data=data0,
        cpg=cpg.init(params.cpg, spec.cfg.cpg_r0),
        ctrl=spec.controller.init(dtype),
        sent=actuator.init(spec.robot_cfg.actuator_weights, robot.N_LEGS, dtype),
        acc=_Acc(
            xy_start=data0.qpos[:2],
            xy_end=data0.qpos[:2],
            xy_fall=data0.qpos[:2],
            fell_at=jnp.asarray(spec.n_steps + 1, jnp.int32),
            sq_err=jnp.zeros(robot.N_LEGS, dtype),
            sq_err_win=jnp.zeros(robot.N_LEGS, dtype),
            abs_u=zeros3,
            abs_u_win=zeros3,
            abs_u_block=zeros3,
            abs_torque=jnp.zeros((), dtype),
            max_u_pl=jnp.zeros((), dtype),
            max_applied=jnp.zeros((), dtype),
            min_up=jnp.ones((), dtype),
            n_rfs_max=jnp.zeros(robot.N_LEGS, jnp.int32),
            n_overflow=jnp.zeros(robot.N_LEGS, jnp.int32),
            invalid=jnp.zeros((), bool),
        ),
        k=jnp.zeros((), jnp.int32),
    )


def _decide(spec: RolloutSpec, variant: robot.Variant, params: Params, key: jax.Array, c: _Carry) -> _Decision:
    """The control step before the physics: CPG, encoder, controller, the friction in force, actuator."""
    idx = spec.index
    dt = spec.robot_cfg.control_period
    dtype = spec.data0.qpos.dtype
    t = c.k.astype(dtype) * dt
    cpg_state, theta = cpg.step(params.cpg, c.cpg, dt)
    theta_ref = jnp.clip(theta, jnp.asarray(idx.joint_low, dtype), jnp.asarray(idx.joint_high, dtype))
    q = c.data.qpos[idx.hip_qpos]
    eps = jax.random.normal(jax.random.fold_in(key, c.k), (robot.N_LEGS,))  # N(0, 1), fresh every step
    q_meas = q + variant.noise_level * jnp.abs(q) * eps
    ctrl_state, out = spec.controller.step(params.pid, c.ctrl, theta_ref, q_meas, dt, params.cerebellum)
    # The segment in force during this step: looked up at the step's midpoint, so a switch time
    # that is a multiple of dt applies from that step on despite float rounding of k * dt.
    friction = robot.floor_friction(robot.friction_at(variant, t + 0.5 * dt))
    sent, applied = actuator.step(spec.robot_cfg.actuator_weights, c.sent, out.torque)  # applied: (substeps, 4)
    u = out.torque if spec.robot_cfg.actuator == "direct" else applied
    return _Decision(cpg_state, ctrl_state, sent, t, theta_ref, out, applied, u, friction)


def _physics(spec: RolloutSpec, model: mjx.Model, data: Any, u: jax.Array, damping: jax.Array,
             friction: jax.Array, scheduled: bool) -> Any:
    """One control step of the engine. The model carries the friction in force when the schedule can
    move (`scheduled`, for the engines that read it, MJX); a caller whose engine reads none (native) may
    pass model=None."""
    m = robot.set_friction(model, spec.index, friction) if scheduled and model is not None else model
    return spec.engine.step(data, u, damping, friction, m)


def _record(spec: RolloutSpec, c: _Carry, dec: _Decision, d: Any) -> tuple[_Carry, Trace]:
    """The control step after the physics (`d`, the engine's new state): accumulators and the record."""
    idx = spec.index
    dt = spec.robot_cfg.control_period
    k_start, k_end = spec.window
    out = dec.out
    k1 = c.k + 1
    xy = d.qpos[:2]
    q_after = d.qpos[idx.hip_qpos]
    bad = ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))) | (
        jnp.max(jnp.abs(d.qvel)) > EXPLODED_QVEL
    )
    a = c.acc
    sq = (dec.theta_ref - q_after) ** 2  # reference and angle at the same time t + dt
    in_win = c.k >= spec.rmse_window_start
    abs_u = jnp.stack([jnp.sum(jnp.abs(u)) for u in (out.u_fb, out.u_lwpr, out.u_pl)])
    up = _up_z(d.qpos)
    first_fall = (up < 0.0) & (a.fell_at > k1)
    acc = _Acc(
        xy_start=jnp.where(k1 == k_start, xy, a.xy_start),
        xy_end=jnp.where(k1 == k_end, xy, a.xy_end),
        xy_fall=jnp.where((k1 <= k_end) & (a.fell_at > k1) & (first_fall | (k1 == k_end)), xy, a.xy_fall),
        fell_at=jnp.where(first_fall, k1, a.fell_at),
        sq_err=a.sq_err + sq,
        sq_err_win=a.sq_err_win + jnp.where(in_win, sq, 0.0),
        abs_u=a.abs_u + abs_u,
        abs_u_win=a.abs_u_win + jnp.where(in_win, abs_u, 0.0),
        abs_u_block=a.abs_u_block + abs_u,
        abs_torque=a.abs_torque + jnp.mean(jnp.abs(out.torque)),
        max_u_pl=jnp.maximum(a.max_u_pl, jnp.max(jnp.abs(out.u_pl))),
        max_applied=jnp.maximum(a.max_applied, jnp.max(jnp.abs(dec.applied))),
        min_up=jnp.minimum(a.min_up, up),
        n_rfs_max=jnp.maximum(a.n_rfs_max, out.n_rfs),
        n_overflow=out.n_overflow,
        invalid=a.invalid | bad,
    )
    record = Trace(dec.t + dt, dec.theta_ref, q_after, out.torque, jnp.mean(dec.applied, axis=0), out.u_fb,
                   out.u_lwpr, out.u_pl, _share(acc.abs_u_block), out.n_rfs, d.qpos[2], d.qvel[2], dec.friction, xy,
                   d.qpos)
    return _Carry(d, dec.cpg, dec.ctrl, dec.sent, acc, k1), record


def _metrics(spec: RolloutSpec, a: _Acc) -> Metrics:
    """A rollout's metrics from its accumulators after the last control step."""
    k_start, _ = spec.window
    n = spec.n_steps
    disp = a.xy_end - a.xy_start
    invalid = a.invalid
    return Metrics(
        distance=jnp.where(invalid, 0.0, jnp.linalg.norm(disp)),
        forward=jnp.where(invalid, 0.0, disp[0]),
        distance_until_fall=jnp.where(invalid | (a.fell_at <= k_start), 0.0,
                                      jnp.linalg.norm(a.xy_fall - a.xy_start)),
        rmse=jnp.sqrt(jnp.mean(a.sq_err) / n),
        rmse_legs=jnp.sqrt(a.sq_err / n),
        rmse_window=jnp.sqrt(jnp.mean(a.sq_err_win) / (n - spec.rmse_window_start)),
        share=_share(a.abs_u),
        share_window=_share(a.abs_u_win),
        n_rfs_max=a.n_rfs_max,
        n_overflow=a.n_overflow,
        mean_abs_torque=a.abs_torque / n,
        max_abs_u_pl=a.max_u_pl,
        max_abs_applied=a.max_applied,
        min_up=a.min_up,
        fallen=a.min_up < 0.0,
        invalid=invalid,
    )


def rollout(
    spec: RolloutSpec,
    model: mjx.Model,
    variant: robot.Variant,
    params: Params,
    key: jax.Array,
) -> tuple[Metrics, Trace]:
    """Simulate one robot for `spec.cfg.duration` seconds. Pure; jit/vmap at the caller.

    Args:
      spec: static description (closed over or passed via functools.partial).
      model: the mjx.Model of this robot (already carrying the variant's damping and first friction);
        None is allowed where the engine reads no model (native).
      variant: this robot's variant (noise level and friction schedule are read here).
      params: CPG and PID parameters of the individual (the controller's state starts fresh here).
      key: PRNG key for the encoder noise of this rollout.
    Returns:
      (metrics, trace); the trace has one record per `trace_every` control steps (the state after the
      last step of each block), or is None when no trace was asked for (trace_every = 0), in which case
      nothing per step is stored at all.
    """
    dtype = spec.data0.qpos.dtype
    zeros3 = jnp.zeros(3, dtype)
    scheduled = variant.n_segments > 1
    carry0 = _start(spec, params, spec.engine.initial_state(dtype))

    def control_step(c: _Carry, _):
        dec = _decide(spec, variant, params, key, c)
        d = _physics(spec, model, c.data, dec.u, variant.hip_damping, dec.friction, scheduled)
        return _record(spec, c, dec, d)

    if spec.cfg.trace_every:
        def block(c, _):
            # Only the block's last record leaves the inner scan (XLA drops the others' work); its
            # contribution ratios cover the whole block.
            c = c._replace(acc=c.acc._replace(abs_u_block=zeros3))
            c, _ = jax.lax.scan(lambda cc, x: (control_step(cc, x)[0], None), c, None, length=spec.block - 1)
            return control_step(c, None)

        final, trace = jax.lax.scan(block, carry0, None, length=spec.n_steps // spec.block)
    else:
        final, _ = jax.lax.scan(lambda c, x: (control_step(c, x)[0], None), carry0, None, length=spec.n_steps)
        trace = None
    return _metrics(spec, final.acc), trace


def make_evaluate(spec: RolloutSpec, in_axes: mjx.Model):
    """The jitted evaluation of a whole batch: individuals x variants in one call.

    Returns `evaluate(model, variants, params, key) -> (Metrics, Trace | None)` with a leading (P, V) shape,
    where `model` is batched over V as described by `in_axes` (see robot.batch_model), `variants` has
    leading axis V and `params` leading axis P. Every individual meets the same noise draws on a
    given variant (common random numbers), so a ranking compares gaits rather than luck.
    """

    s = spec
    s.engine  # noqa: B018  (a spec not resolved by for_call fails here, with its reason, not inside the trace)

    def evaluate(model, variants, params, key):
        n_var = variants.hip_damping.shape[0]
        keys = jax.random.split(key, n_var)
        over_variants = jax.vmap(
            lambda m, v, p, k: rollout(s, m, v, p, k), in_axes=(in_axes, 0, None, 0)
        )
        over_pop = jax.vmap(over_variants, in_axes=(None, None, 0, None))
        return over_pop(model, variants, params, keys)

    return jax.jit(evaluate)


def make_evaluate_flat(spec: RolloutSpec):
    """The jitted evaluation of a flat batch of rollouts, each with its own individual, variant and key.

    Returns `evaluate(model, variants, params, keys) -> (Metrics, Trace | None)` with leading shape (B,),
    where `model` is the unbatched mjx.Model, and `variants`, `params` and `keys` all have leading axis B:
    rollout b runs individual params[b] on variant variants[b] with noise key keys[b]. Each rollout's
    damping and first friction are written into its own copy of the model inside the vmap. With explicit
    per-rollout keys a rollout's inputs do not depend on which batch it sits in, so an experiment can be
    cut into chunks (experiments.evaluate_rollouts) and pair controllers on the same noise draws.
    """

    s = spec
    s.engine  # noqa: B018  (resolved by for_call, see make_evaluate)

    def evaluate(model, variants, params, keys):
        def one(v, p, k):
            return rollout(s, robot.apply_variant(model, s.index, v), v, p, k)

        return jax.vmap(one)(variants, params, keys)

    return jax.jit(evaluate)


def one_scan_problem(specs: list[RolloutSpec]) -> str | None:
    """Why the batches of `specs` (resolved, `for_call`) cannot step in one scan
    (`make_evaluate_arms`), or None where they can.

    They can where the physics is the same: one engine that runs on the JAX device (an engine on the
    host's cores, native, keeps one scan and one host crossing per spec: it steps each batch on the
    host's thread pool already, and a shared crossing would save one per control step, not the
    physics or the cerebellum that set the pace there), the same robot section (the model, timestep,
    control period and actuator; the backend aside) and the same number of control steps, without a
    trace. Controllers, genomes, gains, variants, windows and batch sizes may differ."""
    for s in specs:
        s.engine  # noqa: B018  (each resolved by for_call)
    first = specs[0]
    for s in specs[1:]:
        if s.backend != first.backend:
            return f"robot.backend differs ({first.backend} and {s.backend})"
        for f in dataclasses.fields(robot.RobotConfig):
            a, b = getattr(first.robot_cfg, f.name), getattr(s.robot_cfg, f.name)
            if f.name != "backend" and a != b:
                return f"robot.{f.name} differs ({a} and {b}): another model"
        if s.n_steps != first.n_steps:
            return f"rollout.duration differs ({first.cfg.duration} s and {s.cfg.duration} s)"
        if s.data0.qpos.dtype != first.data0.qpos.dtype:
            return f"the precision differs ({first.data0.qpos.dtype} and {s.data0.qpos.dtype})"
    if physics.ENGINES[first.backend].host:
        return f"the {first.backend} engine steps each batch on the host, one crossing per arm"
    if any(s.cfg.trace_every for s in specs):
        return "a trace is kept"
    return None


def make_evaluate_arms(specs: list[RolloutSpec], in_axes: mjx.Model):
    """The jitted evaluation of several batches (the arms of a sweep) in one `lax.scan` over control steps.

    Returns `evaluate(arms) -> [Metrics]`, where `arms` holds one `(model, variants, params, keys)` per
    spec: `model` batched over V_i as `in_axes` describes (robot.batch_model), `variants` leading V_i,
    `params` leading (S_i, P_i) and `keys` (S_i,), one per run. Arm i's metrics, leading (S_i, P_i, V_i),
    are those of `jax.vmap(make_evaluate(specs[i], in_axes), in_axes=(None, None, 0, 0))` on its inputs:
    the same rollouts on the same noise draws, in another batch layout (one flat batch of every arm's
    robots), which XLA may round differently (~1e-11 apart in float64, tests/test_evolve.py).

    Each scan step runs every arm's controller over its own robots, side by side (an arm without a
    cerebellum carries none), and then one engine step over all arms' robots together, so a small
    sweep on a GPU costs one scan's launches per control step, not one per arm. The specs must pass
    `one_scan_problem` (one model, one engine, one length); the models' unbatched leaves are the first
    arm's.
    """
    reason = one_scan_problem(specs)
    if reason is not None:
        raise ValueError(f"make_evaluate_arms: the batches cannot share a scan: {reason}")
    is_axis = lambda x: x is None  # noqa: E731  (in_axes' leaves: None, unbatched, or 0)

    def flat(model, variants, params, keys):
        """An arm's rollouts as a flat batch, run-major then individual, variant: (s, p, v) -> s*P*V + p*V + v."""
        n_s, n_p = keys.shape[0], jax.tree.leaves(params)[0].shape[1]
        n_v = variants.hip_damping.shape[0]
        s_i, p_i, v_i = (a.reshape(-1) for a in np.indices((n_s, n_p, n_v)))
        per_variant = jax.vmap(lambda k: jax.random.split(k, n_v))(keys)  # (S, V): make_evaluate's split
        return dict(
            shape=(n_s, n_p, n_v),
            params=jax.tree.map(lambda a: a[s_i, p_i], params),
            variants=jax.tree.map(lambda a: a[v_i], variants),
            keys=per_variant[s_i, v_i],
            model=jax.tree.map(lambda ax, a: a if ax is None else a[v_i], in_axes, model, is_leaf=is_axis),
        )

    def evaluate(arms):
        ss = specs
        lead = ss[0]
        dtype = lead.data0.qpos.dtype
        batches = [flat(*arm) for arm in arms]
        sizes = [int(np.prod(b["shape"])) for b in batches]
        ends = np.cumsum(sizes)
        starts = ends - np.asarray(sizes)
        total = int(ends[-1])  # every arm's robots

        def part(tree, i):
            return jax.tree.map(lambda a: a[starts[i]:ends[i]], tree)

        def cat(trees):
            return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)

        model = jax.tree.map(lambda ax, *ms: ms[0] if ax is None else jnp.concatenate(ms), in_axes,
                             *(b["model"] for b in batches), is_leaf=is_axis)
        damping = cat([b["variants"].hip_damping for b in batches])
        # Where any arm's friction can move, every robot's is written each step (a steady arm's gets the
        # value the model already holds: its first segment, floored).
        scheduled = any(b["variants"].n_segments > 1 for b in batches)
        data0 = lead.engine.initial_state(dtype)
        data = jax.tree.map(lambda a: jnp.broadcast_to(a, (total, *jnp.shape(a))), data0)
        carries = [jax.vmap(lambda p, s=s: _start(s, p, data0)._replace(data=None))(b["params"])
                   for s, b in zip(ss, batches)]

        def step(c, _):
            data, carries = c
            decisions = [
                jax.vmap(lambda cc, d, v, p, k, s=s: _decide(s, v, p, k, cc._replace(data=d)))(
                    carries[i], part(data, i), b["variants"], b["params"], b["keys"])
                for i, (s, b) in enumerate(zip(ss, batches))]
            u = jnp.concatenate([dec.u for dec in decisions])
            friction = jnp.concatenate([dec.friction for dec in decisions])
            data = jax.vmap(lambda m, d, uu, dmp, mu: _physics(lead, m, d, uu, dmp, mu, scheduled),
                            in_axes=(in_axes, 0, 0, 0, 0))(model, data, u, damping, friction)
            carries = [jax.vmap(lambda cc, dec, d, s=s: _record(s, cc, dec, d)[0]._replace(data=None))(
                carries[i], decisions[i], part(data, i)) for i, s in enumerate(ss)]
            return (data, carries), None

        (_, carries), _ = jax.lax.scan(step, (data, carries), None, length=lead.n_steps)
        return [jax.tree.map(lambda a, b=b: a.reshape(*b["shape"], *a.shape[1:]),
                             jax.vmap(lambda acc, s=s: _metrics(s, acc))(c.acc))
                for s, b, c in zip(ss, batches, carries)]

    return jax.jit(evaluate)
