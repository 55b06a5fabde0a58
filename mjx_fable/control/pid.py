"""Sampled PID feedback controller on the hip tracking error (Massi et al. 2019, Fig. 1 and Table 2).

At each control sample k, with tracking error e_k = theta_ref,k - q_k (rad) and control period dt (s)::

    I_k = I_{k-1} + e_k dt                       (rectangle rule, I updated before u is formed)
    D_k = (e_k - e_{k-1}) / dt                   (backward difference of the error; D_0 = 0)
    u_k = kp e_k + ki I_k + kd D_k               (N m)

The derivative acts on the error (not on the measurement), as in a textbook parallel PID. On the first
sample there is no previous error, so D_0 = 0 instead of a kick of kd e_0 / dt; `PIDState.started` records
whether a previous error exists. The output is not clipped here: the rollout clips the total command
(PID + cerebellum) to the motor limit.

Pure functions over explicit state: `init(n) -> PIDState` and
`step(params, state, error, dt) -> (state, u)`. Dtypes follow the inputs.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class PIDParams(NamedTuple):
    """PID gains (Table 2); each shape=() (shared by all joints) or shape=(n,) (per joint).

    Attributes:
        kp: N m / rad. Proportional gain.
        ki: N m / (rad s). Integral gain.
        kd: N m s / rad. Derivative gain.
    """

    kp: Array
    ki: Array
    kd: Array


class PIDState(NamedTuple):
    """Controller memory.

    Attributes:
        integral: shape=(n,), rad s. Running integral of the error, sum of e_k dt.
        prev_error: shape=(n,), rad. Error of the previous sample.
        started: shape=(), bool. False before the first step; the derivative term is 0 while False.
    """

    integral: Array
    prev_error: Array
    started: Array


def init(n: int = 4, dtype=jnp.float32) -> PIDState:
    """Zero integral and previous error for n joints, not yet started.

    Args:
        n: number of joints (static).
        dtype: floating dtype of the state; use the dtype of the errors fed to `step`.

    Returns:
        PIDState with integral and prev_error shape=(n,) zeros, started=False.
    """
    zeros = jnp.zeros((n,), dtype)
    return PIDState(integral=zeros, prev_error=zeros, started=jnp.asarray(False))


def step(params: PIDParams, state: PIDState, error: Array, dt) -> tuple[PIDState, Array]:
    """One sample of the discrete PID (see the module docstring for the discretisation).

    Args:
        params: gains, shape=() or (n,).
        state: controller memory.
        error: shape=(n,), rad. Tracking error e_k = reference - measured angle.
        dt: scalar, s. Control period (> 0).

    Returns:
        (new_state, u): u shape=(n,), N m, unclipped feedback torque.
    """
    error = jnp.asarray(error)
    integral = state.integral + error * dt
    derivative = jnp.where(state.started, (error - state.prev_error) / dt, jnp.zeros_like(error))
    u = params.kp * error + params.ki * integral + params.kd * derivative
    new_state = PIDState(integral=integral, prev_error=error, started=jnp.ones_like(state.started))
    return new_state, u
