"""Tests of mjx_fable.control.pid: the sampled PID against a sequence worked out by hand."""

import jax
import jax.numpy as jnp
import numpy as np

from mjx_fable.control import pid

# Hand-worked example: kp = 2, ki = 0.5, kd = 0.1, dt = 0.1 s, errors 1.0, 0.5, -0.5 rad.
#   k=1: I = 0 + 1.0*0.1 = 0.10;             D = 0 (first step);       u = 2*1.0  + 0.5*0.10 + 0      =  2.05
#   k=2: I = 0.10 + 0.5*0.1 = 0.15;          D = (0.5-1.0)/0.1 = -5;   u = 2*0.5  + 0.5*0.15 - 0.1*5  =  0.575
#   k=3: I = 0.15 - 0.5*0.1 = 0.10;          D = (-0.5-0.5)/0.1 = -10; u = 2*-0.5 + 0.5*0.10 - 0.1*10 = -1.95
GAINS = dict(kp=2.0, ki=0.5, kd=0.1)
DT = 0.1
ERRORS = [1.0, 0.5, -0.5]
EXPECTED_U = [2.05, 0.575, -1.95]
EXPECTED_I = [0.10, 0.15, 0.10]


def test_hand_computed_sequence_float64():
    with jax.enable_x64(True):
        params = pid.PIDParams(**{k: jnp.asarray(v, jnp.float64) for k, v in GAINS.items()})
        state = pid.init(1, jnp.float64)
        for e, u_ref, i_ref in zip(ERRORS, EXPECTED_U, EXPECTED_I):
            state, u = pid.step(params, state, jnp.array([e], jnp.float64), DT)
            assert u.dtype == jnp.float64 and state.integral.dtype == jnp.float64
            np.testing.assert_allclose(u, [u_ref], rtol=0, atol=1e-12)
            np.testing.assert_allclose(state.integral, [i_ref], rtol=0, atol=1e-12)
            np.testing.assert_allclose(state.prev_error, [e], rtol=0, atol=0)
        assert bool(state.started)


def test_hand_computed_sequence_float32_in_scan():
    params = pid.PIDParams(**{k: jnp.asarray(v) for k, v in GAINS.items()})
    errors = jnp.asarray(ERRORS)[:, None]  # shape=(3, 1)
    _, us = jax.lax.scan(lambda s, e: pid.step(params, s, e, DT), pid.init(1), errors)
    assert us.dtype == jnp.float32
    np.testing.assert_allclose(us[:, 0], EXPECTED_U, rtol=1e-6, atol=1e-6)  # float32 rounding


def test_first_step_has_no_derivative_kick():
    params = pid.PIDParams(kp=jnp.asarray(0.0), ki=jnp.asarray(0.0), kd=jnp.asarray(1.0))
    state = pid.init(4)
    assert not bool(state.started)
    state, u = pid.step(params, state, jnp.array([1.0, -2.0, 3.0, 0.5]), 0.01)
    np.testing.assert_array_equal(u, np.zeros(4))  # not kd e / dt = 100, -200, ...
    assert bool(state.started)
    _, u = pid.step(params, state, jnp.array([1.5, -2.0, 2.0, 0.5]), 0.01)
    np.testing.assert_allclose(u, [50.0, 0.0, -100.0, 0.0], rtol=1e-5)  # then (e - e_prev) / dt


def test_per_joint_gains_broadcast():
    params = pid.PIDParams(kp=jnp.array([1.0, 2.0, 3.0, 4.0]), ki=jnp.asarray(0.0), kd=jnp.asarray(0.0))
    _, u = pid.step(params, pid.init(4), jnp.ones(4), 0.01)
    np.testing.assert_allclose(u, [1.0, 2.0, 3.0, 4.0])


def test_vmap_over_gains_and_errors_equals_loop():
    kp = jnp.array([0.5, 0.81, 1.0])
    ki = jnp.array([0.001, 0.005, 0.009])
    kd = jnp.array([0.02, 0.04, 0.06])
    errors = jnp.asarray(np.random.default_rng(0).normal(size=(3, 20, 4)), jnp.float32)

    def rollout(params, errs):
        return jax.lax.scan(lambda s, e: pid.step(params, s, e, 0.01), pid.init(4), errs)

    final_b, us_b = jax.jit(jax.vmap(rollout))(pid.PIDParams(kp, ki, kd), errors)
    assert us_b.shape == (3, 20, 4) and final_b.started.shape == (3,)
    for b in range(3):
        params = pid.PIDParams(kp[b], ki[b], kd[b])
        state = pid.init(4)
        for t in range(20):
            state, u = pid.step(params, state, errors[b, t], 0.01)
            np.testing.assert_allclose(us_b[b, t], u, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(final_b.integral[b], state.integral, rtol=1e-6, atol=1e-7)
