"""The cerebellum-like module: one unit learning machine (ULM) per leg (Massi et al. 2019, §2.2).

A ULM is one LWPR model (the granular/cortical layer, ``mjx_fable.control.lwpr``) plus a Purkinje layer over
the same receptive fields. For leg i, with x = (theta_ref_i, q_meas_1..4) (rad, shape (5,); with
``lwpr_inputs="desired"`` x = (theta_ref_i, theta_ref_1..4)) and the PID's torque u_fb,i (N m)::

    p_k      = exp(-1/2 (x - c_k)^T D_k (x - c_k))             activations of the LWPR fields  (Eq. 5)
    u_lwpr   = sum_k p_k y_k(x) / sum_k p_k                     LWPR prediction                 (Eq. 7)
    r_k     += beta u_fb p_k                                    climbing-fibre teaching signal  (Eq. 9)
    u_pl     = sum_k r_k p_k                                    Purkinje layer                  (Eq. 8)
    u_t      = u_fb + u_lwpr + u_pl                             command, u_im = u_lwpr + u_pl   (Eq. 10)
    LWPR    <- update(x, u_t)                                   efference copy of the command

Order inside one control step (the defaults are the DTU group's own code, docs/decisions.md cites it):
  1. ``lwpr.predict_weights`` at x with the model as it stands: u_lwpr and the p_k of the fields that
     entered the prediction (trustworthy ones; ``purkinje_fields="all"``: every active field).
  2. r += beta u_fb p_k (Eq. 9) with this step's PID output, then u_pl from the updated r (Eq. 8;
     ``purkinje_order="before"``: from the r before the update). ``purkinje_output="dcn"`` scales u_pl
     by the authors' deep-nuclear weight.
  3. u_t from Eq. 10, u_t = u_fb + g(t) (u_lwpr + u_pl) with g rising from 0 to 1 over the first
     ``output_ramp`` seconds (``gain``; 1 throughout with output_ramp 0, the paper): the command, sent clipped to the motor limit (what happens to it after that is
     robot.actuator's business).
  4. ``lwpr.update`` on (x, u_t) clipped to the motor limit: the efference copy of what the motor can
     do (``lwpr_target="unclipped"``: u_fb + u_lwpr + u_pl as Eq. 10 writes it and the authors' code
     trains; measured worse here, docs/decisions.md). Creation and pruning happen here; the
     Purkinje weights then follow their fields (``lwpr.update_with_origin``): a new field starts with
     r = 0, a pruned field's r is dropped, a moved field keeps its r.

Pure functions over a typed state, vmapped over the four legs (never a Python loop over legs)::

    spec = cerebellum.make_spec(CerebellumConfig(), 1.56)  # static, hashable; motor limit in N m
    state = cerebellum.init(spec, jnp.float32)           # leaves with leading axis 4
    state, out = cerebellum.step(spec, state, theta_ref, q_meas, u_fb, dt=0.02)
"""


import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_fable.control import lwpr
from mjx_fable.robot import N_LEGS

N_IN = 1 + N_LEGS  # this leg's reference angle and the four measured hip angles


LWPR_TARGETS = ("unclipped", "clipped")
LWPR_INPUTS = ("measured", "desired")
PURKINJE_ORDERS = ("after", "before")
PURKINJE_FIELDS = ("trusted", "all")
PURKINJE_OUTPUTS = ("pl", "dcn")

# The DCN weight of the DTU group's code (LWPRandC_class.py L36-38): LTP and LTD rates, exponent 1.
DCN_LTP = 1e-5
DCN_LTD = 1e-4


@dataclasses.dataclass(frozen=True)
class CerebellumConfig:
    """The `cerebellum` config section. LWPR parameters under the library's names (§2.4, Table 2);
    every other LWPR parameter stays at the library's default (``lwpr.LWPRConfig``). The defaults of the
    loop's choices follow the DTU group's own code where the paper is silent or departs from it
    (docs/decisions.md, "Cerebellum as its authors' code runs it", cites each file and line).

    max_rfs: receptive-field capacity K per leg (fields beyond it are counted as overflow). 32: 1.5 x
      the most fields any leg grew in scripts/measure_rf_capacity.py's 120 s runs (19 at 5 % encoder
      noise, 20 at U(0, 10 %)), rounded up to a multiple of 8.
    init_D: distance metric of a new field, times the identity (1/rad^2).
    init_alpha: initial learning rate of the distance metric.
    w_gen: create a field where no activation exceeds this.
    add_threshold: MSE ratio for adding a projection direction.
    beta: Purkinje learning rate of Eq. 9 (0 turns the Purkinje layer off).
    update_D, diag_only, meta: the LWPR's distance-metric learning (off / diagonal / no meta learning
      in the authors' code; the library's default learns D).
    lwpr_inputs: what the four angles of x are: "measured" (the encoders' q_meas_1..4, as the paper's §2.2
      and the authors' code feed them) or "desired" (the references theta_ref_1..4: Kawato's
      feedback-error learning, where the inverse model is a function of the desired trajectory, so what it
      learns stays feedforward). With measured inputs the LWPR, trained on a target that holds u_fb, learns
      the PID's state feedback and raises the loop's gain each update; docs/decisions.md ("The LWPR's
      inputs") has the measurements that chose the default.
    lwpr_target: what the LWPR is trained on: "clipped" (the command clipped to the motor limit, the
      efference copy of what the motor can do; the default, a measured departure) or "unclipped"
      u_fb + u_lwpr + u_pl (Eq. 10 as written and the authors' code).
    purkinje_order: "after": u_pl from the weights r just updated by Eq. 9 (the authors' code);
      "before": from the weights before it.
    purkinje_fields: the p_k of Eqs. 8-9: "trusted" the activations of the fields that enter the
      LWPR's prediction (trustworthy ones; the modified library's predict weights), or "all" fields.
    purkinje_output: "pl" the Purkinje sum of Eq. 8 goes into the command; "dcn" it is scaled by the
      authors' deep-nuclear weight (LTP/LTD rule of LWPRandC_class.py L88-95) first.
    purkinje_antiwindup: skip Eq. 9 on a step whose command the motor limit clips while u_fb pushes
      the same way (conditional integration; neither the paper nor the authors' code has it).
    purkinje_leak: per-step fraction by which every r_k decays before Eq. 9 (0: none, as in the paper
      and the authors' code). Default 1e-3, a 20 s time constant at the 20 ms period: without it r
      integrates u_fb for as long as the motor saturates and |u_pl| grows without bound (measured 34 ->
      72 N m from 60 to 120 s); with it |u_pl| settles (11 -> 13 N m) and tracking is the best measured
      (docs/decisions.md). A departure from the paper and the authors' code.
    output_ramp: seconds over which u_im = u_lwpr + u_pl is faded into the command, linearly from 0 at the
      rollout's start (0: in full from the first step, the paper and the authors' code). The LWPR learns
      from the first step either way; only what reaches the motor is scaled. Default 5 s: a new field's
      linear model, fitted from its first ~10 samples while the CPG's amplitude is still growing,
      extrapolates to several N m as the gait widens (7 N m at 0.46 s measured, 4.5 x the motor limit),
      and under the summed-effort actuator those commands flip evolved gaits in the first 0.6-4 s that the
      PID alone walks. A departure from the paper; docs/decisions.md ("Fading the cerebellum in") has the
      measurements.
    """

    max_rfs: int = 32
    init_D: float = 0.7
    init_alpha: float = 500.0
    w_gen: float = 0.6
    add_threshold: float = 0.95
    beta: float = 0.07
    update_chunk: int = 0  # lwpr.LWPRConfig.update_chunk: 0 every slot per update, m > 0 the active ones, m at a time
    update_D: bool = False
    diag_only: bool = True
    meta: bool = False
    lwpr_inputs: str = "desired"
    lwpr_target: str = "clipped"
    purkinje_order: str = "after"
    purkinje_fields: str = "trusted"
    purkinje_output: str = "pl"
    purkinje_antiwindup: bool = False
    purkinje_leak: float = 1e-3
    output_ramp: float = 5.0

    def __post_init__(self):
        if not self.beta >= 0.0:
            raise ValueError(f"cerebellum.beta: must be >= 0, got {self.beta}")
        if not 0.0 <= self.purkinje_leak < 1.0:
            raise ValueError(f"cerebellum.purkinje_leak: must lie in [0, 1), got {self.purkinje_leak}")
        if not (isinstance(self.output_ramp, (int, float)) and 0.0 <= self.output_ramp < 1e6):
            raise ValueError(f"cerebellum.output_ramp: must be a number of seconds >= 0, got {self.output_ramp!r}")
        if not isinstance(self.purkinje_antiwindup, (bool, np.bool_)):
            raise ValueError(f"cerebellum.purkinje_antiwindup: must be a bool, got {self.purkinje_antiwindup!r}")
        for key, allowed in (("lwpr_inputs", LWPR_INPUTS), ("lwpr_target", LWPR_TARGETS), ("purkinje_order", PURKINJE_ORDERS),
                             ("purkinje_fields", PURKINJE_FIELDS), ("purkinje_output", PURKINJE_OUTPUTS)):
            if getattr(self, key) not in allowed:
                raise ValueError(f"cerebellum.{key}: must be one of {list(allowed)}, got {getattr(self, key)!r}")
        # The LWPR config checks the rest; its message names the LWPR field, which is ours too.
        try:
            self.lwpr_config()
        except ValueError as e:
            raise ValueError(str(e).replace("LWPRConfig.", "cerebellum.")) from None

    def lwpr_config(self) -> lwpr.LWPRConfig:
        return lwpr.LWPRConfig(n_in=N_IN, max_rfs=self.max_rfs, init_D=self.init_D,
                               init_alpha=self.init_alpha, w_gen=self.w_gen,
                               add_threshold=self.add_threshold, update_chunk=self.update_chunk,
                               update_D=self.update_D, diag_only=self.diag_only, meta=self.meta)


@dataclasses.dataclass(frozen=True)
class CerebellumSpec:
    """Static description read at trace time: the LWPR config, beta, the motor limit (N m) and the
    loop's choices (CerebellumConfig)."""

    lwpr: lwpr.LWPRConfig
    beta: float
    motor_limit: float
    lwpr_inputs: str = CerebellumConfig.lwpr_inputs
    lwpr_target: str = CerebellumConfig.lwpr_target  # the loop's choices default to the config's
    purkinje_order: str = CerebellumConfig.purkinje_order
    purkinje_fields: str = CerebellumConfig.purkinje_fields
    purkinje_output: str = CerebellumConfig.purkinje_output
    purkinje_antiwindup: bool = CerebellumConfig.purkinje_antiwindup
    purkinje_leak: float = CerebellumConfig.purkinje_leak
    output_ramp: float = CerebellumConfig.output_ramp


def make_spec(cfg: CerebellumConfig, motor_limit: float) -> CerebellumSpec:
    return CerebellumSpec(lwpr=cfg.lwpr_config(), beta=float(cfg.beta), motor_limit=float(motor_limit),
                          lwpr_inputs=cfg.lwpr_inputs, lwpr_target=cfg.lwpr_target, purkinje_order=cfg.purkinje_order,
                          purkinje_fields=cfg.purkinje_fields, purkinje_output=cfg.purkinje_output,
                          purkinje_antiwindup=bool(cfg.purkinje_antiwindup), purkinje_leak=float(cfg.purkinje_leak),
                          output_ramp=float(cfg.output_ramp))


class ULMState(NamedTuple):
    """One leg's learning machine; the cerebellum's state is this with a leading axis of 4 legs."""

    lwpr: lwpr.LWPRState
    r: jax.Array  # shape=(K,), N m: Purkinje weight of the field in each slot (0 in empty slots)
    w_dcn: jax.Array  # shape=(): the deep-nuclear weight (purkinje_output "dcn"; stays 0 under "pl")
    dcn: jax.Array  # shape=(), N m: the last deep-nuclear output (purkinje_output "dcn")
    t: jax.Array  # shape=(), s: time since the rollout began (output_ramp)


class Output(NamedTuple):
    """Per-leg outputs of one step, each shape (4,)."""

    u_lwpr: jax.Array  # N m, Eq. 7, times the fade-in factor `gain` (what enters the command)
    u_pl: jax.Array  # N m, Eq. 8, times the fade-in factor `gain`
    u_t: jax.Array  # N m, the command of Eq. 10 as sent (clipped to the motor limit)
    n_rfs: jax.Array  # int32, active receptive fields after the step
    n_overflow: jax.Array  # int32, updates so far that wanted a new field while all K slots were full


def init(spec: CerebellumSpec, dtype=jnp.float32) -> ULMState:
    """Four empty ULMs (no field, all r = 0)."""
    zero = jnp.zeros((), dtype)
    one = ULMState(lwpr=lwpr.init(spec.lwpr, dtype), r=jnp.zeros((spec.lwpr.max_rfs,), dtype), w_dcn=zero, dcn=zero, t=zero)
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (N_LEGS,) + a.shape), one)


def inputs(theta_ref: jax.Array, q_meas: jax.Array, source: str = "measured") -> jax.Array:
    """LWPR inputs of the four legs, shape (4, 5): row i = (theta_ref_i, a_1..4), rad, where a is q_meas
    (source "measured", the paper) or theta_ref (source "desired", CerebellumConfig.lwpr_inputs)."""
    angles = q_meas if source == "measured" else theta_ref
    return jnp.concatenate([theta_ref[:, None], jnp.broadcast_to(angles, (N_LEGS, N_LEGS))], axis=1)


class Hyper(NamedTuple):
    """Per-rollout cerebellum hyper-parameters as arrays (`rollout.Params.cerebellum`), so that one
    vmapped call can run an ablation grid over them; None (the default) uses the config's values.

    beta: () the Purkinje rate of Eq. 9. lwpr: the LWPR's creation parameters (w_gen, init_D,
    init_alpha, and a field capacity <= cerebellum.max_rfs), lwpr.Hyper.
    """

    beta: jax.Array
    lwpr: lwpr.Hyper


def hyper(spec: CerebellumSpec, beta=None, w_gen=None, init_D=None, init_alpha=None, capacity=None,
          dtype=jnp.float32) -> Hyper:
    """Hyper-parameters for one rollout (scalars) or a batch (arrays broadcast to one shape S; every leaf
    then has leading shape S, ready for vmap). A value left None is the spec's (the config's). Concrete
    values are checked, and a bad one is named: beta >= 0, w_gen in (0, 1), init_D > 0, init_alpha > 0,
    capacity an integer in [1, cerebellum.max_rfs] (the slots are the program's shape)."""
    cfg = spec.lwpr
    d0 = np.asarray(cfg.init_D)
    a0 = np.asarray(cfg.init_alpha)
    if not (np.allclose(d0, d0[0, 0] * np.eye(cfg.n_in)) and np.allclose(a0, a0.flat[0])):
        raise ValueError("cerebellum.hyper: the config's init_D / init_alpha are not scalar multiples; "
                         "give init_D and init_alpha explicitly")
    vals = {
        "beta": spec.beta if beta is None else beta,
        "w_gen": cfg.w_gen if w_gen is None else w_gen,
        "init_D": float(d0[0, 0]) if init_D is None else init_D,
        "init_alpha": float(a0.flat[0]) if init_alpha is None else init_alpha,
        "capacity": cfg.max_rfs if capacity is None else capacity,
    }
    arrs = dict(zip(vals, np.broadcast_arrays(*[np.asarray(v, np.float64) for v in vals.values()])))
    checks = {
        "beta": (arrs["beta"] >= 0, ">= 0"),
        "w_gen": ((arrs["w_gen"] > 0) & (arrs["w_gen"] < 1), "in (0, 1)"),
        "init_D": (arrs["init_D"] > 0, "> 0"),
        "init_alpha": (arrs["init_alpha"] > 0, "> 0"),
        "capacity": ((arrs["capacity"] >= 1) & (arrs["capacity"] <= cfg.max_rfs)
                     & (arrs["capacity"] == np.round(arrs["capacity"])), f"an integer in [1, max_rfs={cfg.max_rfs}]"),
    }
    for name, (ok, what) in checks.items():
        if not np.all(ok):
            raise ValueError(f"cerebellum.{name}: must be {what}, got {arrs[name][~ok].ravel()[:3].tolist()}")
    shape = arrs["beta"].shape
    flat = {k: jnp.asarray(v.reshape(-1)) for k, v in arrs.items()}

    def one(b, w, d, a, c):
        return Hyper(jnp.asarray(b, dtype), lwpr.hyper_from(cfg, w, d, a, c.astype(jnp.int32), dtype))

    out = jax.vmap(one)(flat["beta"], flat["w_gen"], flat["init_D"], flat["init_alpha"], flat["capacity"])
    return jax.tree.map(lambda a: a.reshape(shape + a.shape[1:]), out)


def _dcn(w_dcn, dcn, c):
    """The DTU group's deep-nuclear weight (LWPRandC_class.py L88-95, exponent alpha = 1): with the
    Purkinje sum c, unless c is 0 or -1, w += LTP c (1 - 1/(dcn + 1)) - LTD (1 - c); the output is c w.
    At dcn = -1 the rule divides by zero, as there: the step then leaves w as it is."""
    den = dcn + 1.0
    ok = (c != 0.0) & (c != -1.0) & (den != 0.0)
    dw = DCN_LTP * c * (1.0 - 1.0 / jnp.where(den != 0.0, den, 1.0)) - DCN_LTD * (1.0 - c)
    w_dcn = jnp.where(ok, w_dcn + dw, w_dcn)
    return w_dcn, c * w_dcn


def gain(spec: CerebellumSpec, t: jax.Array) -> jax.Array:
    """The factor on u_im = u_lwpr + u_pl at time t (s) since the rollout began: t / output_ramp up to 1
    (1 from the start when output_ramp is 0, the paper)."""
    if spec.output_ramp <= 0.0:
        return jnp.ones_like(t)
    return jnp.clip(t / spec.output_ramp, 0.0, 1.0)


def ulm_step(spec: CerebellumSpec, state: ULMState, x: jax.Array, u_fb: jax.Array, hyper: Hyper | None = None,
             dt: float | None = None):
    """One leg: x shape (5,) rad, u_fb shape () N m -> (state, (u_lwpr, u_pl, u_t)), in the module's order.
    `hyper` (per-rollout arrays) replaces the spec's beta and LWPR creation parameters; dt (s) is the
    control period, which the clock of output_ramp advances by (needed when output_ramp > 0)."""
    if dt is None:
        if spec.output_ramp > 0.0:
            raise ValueError("cerebellum.step: output_ramp > 0 fades u_im in over time; pass the control period dt")
        dt = 0.0
    g = gain(spec, state.t)
    beta = spec.beta if hyper is None else hyper.beta
    # 1. Eq. 7 and the p_k of Eq. 5: every active field's, or those that entered the prediction.
    if spec.purkinje_fields == "trusted":
        u_lwpr, p = lwpr.predict_weights(spec.lwpr, state.lwpr, x)
    else:
        u_lwpr, p = lwpr.predict(spec.lwpr, state.lwpr, x)
    r_old = (1.0 - spec.purkinje_leak) * state.r if spec.purkinje_leak else state.r
    teach = beta * u_fb * p  # 2. Eq. 9
    if spec.purkinje_antiwindup:
        # The command the weights would make, and whether the limit clips it the way u_fb pushes.
        u_try = u_fb + g * (u_lwpr + jnp.sum(((r_old + teach) if spec.purkinje_order == "after" else r_old) * p))
        teach = jnp.where((jnp.abs(u_try) > spec.motor_limit) & (u_fb * u_try > 0.0), 0.0, teach)
    r = r_old + teach
    u_pl = jnp.sum((r if spec.purkinje_order == "after" else r_old) * p)  # Eq. 8
    w_dcn, dcn = state.w_dcn, state.dcn
    if spec.purkinje_output == "dcn":
        w_dcn, dcn = _dcn(state.w_dcn, state.dcn, u_pl)
        u_pl = dcn
    u_lwpr, u_pl = g * u_lwpr, g * u_pl  # faded in over output_ramp: what enters the command
    u_raw = u_fb + u_lwpr + u_pl  # Eq. 10
    u_t = jnp.clip(u_raw, -spec.motor_limit, spec.motor_limit)  # 3. what the motor is sent
    target = u_raw if spec.lwpr_target == "unclipped" else u_t
    model, _, _, origin = lwpr.update_with_origin(spec.lwpr, state.lwpr, x, target,
                                                  None if hyper is None else hyper.lwpr)  # 4.
    r = jnp.where(origin >= 0, r[jnp.maximum(origin, 0)], 0.0)
    return ULMState(lwpr=model, r=r, w_dcn=w_dcn, dcn=dcn, t=state.t + dt), (u_lwpr, u_pl, u_t)


def step(spec: CerebellumSpec, state: ULMState, theta_ref: jax.Array, q_meas: jax.Array,
         u_fb: jax.Array, hyper: Hyper | None = None, dt: float | None = None) -> tuple[ULMState, Output]:
    """All four legs at once (vmap). theta_ref, q_meas: shape (4,) rad; u_fb: shape (4,) N m; `hyper`
    (the same for the four legs) replaces the config's hyper-parameters; dt (s) the control period
    (`ulm_step`)."""
    state, (u_lwpr, u_pl, u_t) = jax.vmap(lambda s, x, u: ulm_step(spec, s, x, u, hyper, dt))(
        state, inputs(theta_ref, q_meas, spec.lwpr_inputs), u_fb)
    return state, Output(u_lwpr=u_lwpr, u_pl=u_pl, u_t=u_t, n_rfs=state.lwpr.n_rfs,
                         n_overflow=state.lwpr.n_overflow)
