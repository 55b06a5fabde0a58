"""Control: the paper's Figure 1 from the CPG's reference to the hip torque, and the controllers a rollout
can run behind one small interface (STYLE principle 13).

The parts, one module each: `cpg` (Eqs. 1-4, the reference), `pid` (the feedback u_fb), `lwpr` (locally
weighted projection regression, fixed capacity) and `cerebellum` (the four ULMs: Eqs. 5-10). This
package's own face is the controller registry below; a new controller is a module with its step beside
these and one entry in `CONTROLLERS` (an adaptor to the interface), nothing in the rollout or `evolve`.

A controller is a pair of pure functions over its own state, built once from the config::

    state = ctrl.init(dtype)                                          # fresh at every rollout
    state, out = ctrl.step(pid_params, state, theta_ref, q_meas, dt, hyper)  # one control step

theta_ref and q_meas have shape (4,) (rad), dt is the control period (s); ``hyper`` is
a `cerebellum.Hyper` of per-rollout arrays or None (the config's values; ignored by ``pid``); ``out`` is a
`ControlOutput`. The rollout only reads ``out``; it never learns which controller runs, and neither
does `evolve`. Registered by name in `CONTROLLERS` (the config's ``rollout.controller``):

- ``pid``: torque = clip(u_fb) (Eq. 10 without u_im). u_lwpr and u_pl are constant zeros and the
  field counts are 0, so no LWPR is in the carry or the traced graph.
- ``pid+cerebellum``: u_fb from the PID, then the four ULMs (`cerebellum`) add u_lwpr + u_pl.
"""


from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from mjx_fable.control import cerebellum, pid
from mjx_fable.robot import MOTOR_LIMIT, N_LEGS


class ControlOutput(NamedTuple):
    """What a controller hands the rollout each step; each shape (4,)."""

    torque: jax.Array  # N m, the command u_t as sent, clipped to the motor limit (robot.actuator applies it)
    u_fb: jax.Array  # N m, PID output (unclipped)
    u_lwpr: jax.Array  # N m, Eq. 7 (zeros under `pid`)
    u_pl: jax.Array  # N m, Eq. 8 (zeros under `pid`)
    n_rfs: jax.Array  # int32, receptive fields per leg (zeros under `pid`)
    n_overflow: jax.Array  # int32, per leg: updates that wanted a new field while all K slots were full


class Controller(NamedTuple):
    """A controller: `init(dtype) -> state`, `step(pid_params, state, theta_ref, q_meas, dt, hyper=None)`."""

    name: str
    init: Callable[[Any], Any]
    step: Callable[..., tuple[Any, ControlOutput]]


def _pid_only() -> Controller:
    def init(dtype):
        return pid.init(N_LEGS, dtype)

    def step(pid_params, state, theta_ref, q_meas, dt, hyper=None):
        state, u_fb = pid.step(pid_params, state, theta_ref - q_meas, dt)
        zeros = jnp.zeros_like(u_fb)
        none = jnp.zeros(u_fb.shape, jnp.int32)
        torque = jnp.clip(u_fb, -MOTOR_LIMIT, MOTOR_LIMIT)
        return state, ControlOutput(torque, u_fb, zeros, zeros, none, none)

    return Controller("pid", init, step)


class PIDCerebellumState(NamedTuple):
    pid: pid.PIDState
    cerebellum: cerebellum.ULMState  # leading axis 4 (legs)


def _pid_cerebellum(cfg: cerebellum.CerebellumConfig) -> Controller:
    spec = cerebellum.make_spec(cfg, MOTOR_LIMIT)

    def init(dtype):
        return PIDCerebellumState(pid.init(N_LEGS, dtype), cerebellum.init(spec, dtype))

    def step(pid_params, state, theta_ref, q_meas, dt, hyper=None):
        pid_state, u_fb = pid.step(pid_params, state.pid, theta_ref - q_meas, dt)
        cb_state, out = cerebellum.step(spec, state.cerebellum, theta_ref, q_meas, u_fb, hyper, dt)
        return PIDCerebellumState(pid_state, cb_state), ControlOutput(
            out.u_t, u_fb, out.u_lwpr, out.u_pl, out.n_rfs, out.n_overflow)

    return Controller("pid+cerebellum", init, step)


CONTROLLERS = {
    "pid": lambda cfg: _pid_only(),
    "pid+cerebellum": _pid_cerebellum,
}


def make(name: str, cfg: cerebellum.CerebellumConfig = cerebellum.CerebellumConfig()) -> Controller:
    """The controller registered as `name`; `cfg` is read only by controllers with a cerebellum."""
    if name not in CONTROLLERS:
        raise ValueError(f"rollout.controller: must be one of {sorted(CONTROLLERS)}, got {name!r}")
    return CONTROLLERS[name](cfg)
