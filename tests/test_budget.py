"""mjx_fable.budget: the inverse-dynamics torque of a reference equals the hip's equation of motion by hand,
the derivatives are the reference's, and the ideal tracker's floor behaves as a floor (near zero with
torque to spare, large when starved)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from mjx_fable import budget, genome, robot


def _table1_cpg():
    g = genome.genome_spec(evolve_pid=False)
    c, _ = genome.decode(g, genome.to_physical(g, genome.initial_search(g)), fixed_pid=genome.FIXED_PID,
                         coupling=5.0, gamma=4.0)
    return c


def test_central_differences_of_a_sine():
    dt = 0.002
    t = np.arange(0, 1.0 + dt / 2, dt)
    q = np.stack([0.8 * np.sin(6.0 * t)] * 4, axis=1)
    v, a = budget.derivatives(q, dt)
    # Central differences err by O(dt^2 w^3 A) = 4e-6 x 173 x 0.8 rad/s and x w for the acceleration.
    np.testing.assert_allclose(v[:, 0], 4.8 * np.cos(6.0 * t[1:-1]), atol=1e-3)
    np.testing.assert_allclose(a[:, 0], -28.8 * np.sin(6.0 * t[1:-1]), atol=5e-3)


def test_swing_inverse_dynamics_is_the_hips_equation_of_motion():
    # Without Coulomb friction, a leg with its centre of mass on the hip axis (the SDF's, robot.py) needs
    # tau = (I_leg + armature) a + damping v in the air: no gravity term, no coupling through the welded torso.
    cfg = robot.RobotConfig(hip_frictionloss=0.0)
    m = budget.welded_model(cfg, lifted=True)
    rng = np.random.default_rng(0)
    q = rng.uniform(-1.2, 1.2, (20, 4))
    v = rng.uniform(-8.0, 8.0, (20, 4))
    a = rng.uniform(-200.0, 200.0, (20, 4))
    tau = budget.inverse_torque(m, q, v, a, damping=0.15)
    want = (robot.SDF_LEG_IYY + cfg.armature) * a + 0.15 * v
    np.testing.assert_allclose(tau, want, rtol=1e-9, atol=1e-9)


def test_the_floor_is_near_zero_with_torque_to_spare_and_large_when_starved():
    lim = {"starved": 0.2, "motor": robot.MOTOR_LIMIT, "none": math.inf}
    out = budget.budget(robot.RobotConfig(), _table1_cpg(), duration=3.0, rmse_start=1.0, limits=lim)
    swing = out["floor"]["swing"]
    assert swing["none"]["rmse"] < 0.01  # the ideal tracker with no limit follows the reference
    assert swing["starved"]["rmse"] > 2 * swing["motor"]["rmse"] > 2 * swing["none"]["rmse"]
    assert swing["starved"]["rmse"] > 0.1
    # The share of the time the reference needs more than a limit falls as the limit rises.
    above = out["swing"]["above"]
    assert all(s >= m for s, m in zip(above["starved"], above["motor"]))
    assert max(above["starved"]) > 0.5
    # RMS of the swing torque is at least the damping part's (the other terms add to it on average).
    assert all(r > 0.8 * d for r, d in zip(out["swing"]["rms"], out["swing"]["damping_rms"]))
    assert set(out["floor"]["stance"]) == set(lim) and "stance" in out
