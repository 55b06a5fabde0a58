"""Tests of mjx_fable.control.cpg against Eqs. 1-4 of Massi et al. 2019 and a float64 NumPy reference loop."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_fable.control import cpg

TWO_PI = 2.0 * math.pi
TABLE1_DUTY = (0.12, 0.75, 0.40, 0.85)  # Table 1 initial duty cycles, legs 1..4
TABLE1_SHIFTS = (0.001, 1.14, 4.35)  # Table 1 initial phase shifts 1-2, 2-3, 3-4, rad


def make_params(mu=(1.0, 1.0, 0.88, 0.88), omega=5.0, shifts=TABLE1_SHIFTS, duty=TABLE1_DUTY,
                offset=(-0.36, 0.32, -0.31, 0.92), coupling=5.0, gamma=5.0, dtype=None):
    """CPGParams from plain numbers; dtype None = JAX default float (float64 under enable_x64)."""
    dtype = dtype or jnp.asarray(0.0).dtype
    f = lambda v: jnp.asarray(v, dtype)
    return cpg.CPGParams(
        mu=f(mu), omega=f(np.broadcast_to(omega, (4,))),
        psi=cpg.phase_matrix(cpg.locked_phases(*(f(s) for s in shifts))),
        duty=f(duty), offset=f(offset), coupling=f(coupling), gamma=f(gamma))


def rollout(params, state, dt, n_steps):
    """lax.scan of cpg.step; returns the final state and theta of every step, shape=(n_steps, 4)."""
    return jax.lax.scan(lambda s, _: cpg.step(params, s, dt), state, None, length=n_steps)


def angle_diff(a, b):
    """a - b wrapped to (-pi, pi]."""
    return np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b))))


def test_locked_phases_and_phase_matrix_follow_the_chain():
    phi_star = cpg.locked_phases(0.5, 1.0, 2.0)
    np.testing.assert_allclose(phi_star, [0.0, 0.5, 1.5, 3.5], rtol=0, atol=1e-7)
    psi = np.asarray(cpg.phase_matrix(phi_star))
    np.testing.assert_allclose(psi[0, 1], 0.5, atol=1e-7)  # psi_12 = delta12
    np.testing.assert_allclose(psi[1, 2], 1.0, atol=1e-7)  # psi_23 = delta23
    np.testing.assert_allclose(psi[2, 3], 2.0, atol=1e-7)  # psi_34 = delta34
    np.testing.assert_allclose(psi, -psi.T, atol=1e-7)
    for i in range(4):
        for j in range(4):
            for k in range(4):  # consistency: no frustrated triangle in the coupling
                np.testing.assert_allclose(psi[i, j] + psi[j, k], psi[i, k], atol=1e-6)


def test_init_starts_at_r0_and_the_locked_phases():
    params = make_params()
    state = cpg.init(params, r0=0.2)
    np.testing.assert_allclose(state.r, [0.2] * 4, rtol=1e-7)
    expected = np.mod(np.cumsum([0.0, *TABLE1_SHIFTS]), TWO_PI)  # 0.001 + 1.14 + 4.35 > 2 pi: wrapped
    np.testing.assert_allclose(state.phi, expected, atol=1e-6)
    assert np.all((np.asarray(state.phi) >= 0) & (np.asarray(state.phi) < TWO_PI))


def test_radius_converges_to_sqrt_mu():
    # gamma = 5: from r0 = 0.1 the radius escapes in < 1 s and then decays at rate 2 gamma mu >= 5/s, so
    # after 6 s the remaining error is < 1e-9 relative; Euler has sqrt(mu) as an exact fixed point.
    with jax.enable_x64(True):
        mu = np.array([0.5, 1.0, 1.56, 0.88])
        params = make_params(mu=mu, gamma=5.0)
        final, _ = jax.jit(rollout, static_argnums=(2, 3))(params, cpg.init(params, 0.1), 1e-3, 6000)
        np.testing.assert_allclose(final.r, np.sqrt(mu), rtol=1e-8)


def test_phases_lock_to_psi_from_a_perturbed_start():
    # With a consistent psi, phi - phi* obeys identical all-to-all Kuramoto dynamics, whose synchronous
    # state attracts almost every start; linearised, differences decay at 4 w = 20/s, so 10 s suffices.
    with jax.enable_x64(True):
        shifts = (1.19, 5.9, 1.4)  # Table 1 adapt-after-evo result (phases wrap around the circle)
        params = make_params(shifts=shifts, coupling=5.0, omega=4.9)
        start = cpg.init(params)
        start = start._replace(phi=jnp.mod(start.phi + jnp.array([2.0, -1.5, 0.7, 2.9]), TWO_PI))
        psi = np.asarray(params.psi)
        err0 = angle_diff(start.phi[None, :] - start.phi[:, None], psi)
        assert np.max(np.abs(err0)) > 1.0  # the start really is far from the locked pattern
        final, _ = jax.jit(rollout, static_argnums=(2, 3))(params, start, 1e-3, 10000)
        phi = np.asarray(final.phi)
        err = angle_diff(phi[None, :] - phi[:, None], psi)  # phi_j - phi_i - psi_ij mod 2 pi
        np.testing.assert_allclose(err, 0.0, atol=1e-8)
        # Once locked, every coupling term vanishes and each phase advances by exactly omega dt.
        nxt, _ = cpg.step(params, final, 1e-3)
        np.testing.assert_allclose(angle_diff(nxt.phi, final.phi), 4.9e-3, rtol=1e-6)


@pytest.mark.parametrize("duty", [0.0, 0.12, 0.29, 0.5, 0.75, 0.9, 1.0])
def test_warp_spends_fraction_d_of_the_period_in_the_first_half_cycle(duty):
    n = 200_000
    phi = np.arange(n) * (TWO_PI / n)  # uniform grid over one period
    with jax.enable_x64(True):
        phi_l = np.asarray(cpg.phase_warp(jnp.asarray(phi), jnp.asarray(duty)))
    d_eff = min(max(duty, cpg.DUTY_EPS), 1.0 - cpg.DUTY_EPS)  # 0 and 1 are clamped
    fraction = np.mean(phi_l < math.pi)
    assert abs(fraction - d_eff) <= 2.0 / n
    assert np.all(np.diff(phi_l) > 0)  # monotone ...
    assert phi_l[0] == 0.0 and phi_l[-1] < TWO_PI  # ... from [0, 2 pi) onto [0, 2 pi)


@pytest.mark.parametrize("duty", [0.0, 0.12, 0.5, 0.85, 0.9])
def test_warp_is_continuous(duty):
    with jax.enable_x64(True):
        d = min(max(duty, cpg.DUTY_EPS), 1.0 - cpg.DUTY_EPS)
        eps = 1e-9
        warp = lambda x: float(cpg.phase_warp(jnp.asarray(x), jnp.asarray(duty)))
        # Both branches give pi at the breakpoint 2 pi d.
        assert abs(warp(TWO_PI * d - eps) - math.pi) < 1e-6
        assert abs(warp(TWO_PI * d) - math.pi) < 1e-12
        assert abs(warp(TWO_PI * d + eps) - math.pi) < 1e-6
        # phi_L -> 2 pi at the end of the period, so cos(phi_L) joins its value at phi = 0.
        assert abs(warp(TWO_PI - eps) - TWO_PI) < 1e-6
        # Everywhere on a fine grid, jumps are bounded by the steeper slope times the grid step.
        n = 100_000
        phi = np.arange(n + 1) * (TWO_PI / n)
        theta = np.cos(np.asarray(cpg.phase_warp(jnp.asarray(phi[:-1]), jnp.asarray(duty))))
        theta = np.append(theta, theta[0])  # wrap around the period
        slope = max(1 / (2 * d), 1 / (2 * (1 - d)))
        assert np.max(np.abs(np.diff(theta))) <= 1.01 * slope * TWO_PI / n


def numpy_reference(mu, omega, psi, duty, offset, w, gamma, r, phi, dt, n_steps):
    """Independent float64 NumPy loop of Eqs. 1-4 (explicit Euler, output from the new state)."""
    thetas = np.empty((n_steps, 4))
    coupling = w * (np.ones((4, 4)) - np.eye(4))
    d = np.clip(duty, 0.01, 0.99)
    for t in range(n_steps):
        dr = gamma * (mu - r**2) * r
        dphi = omega.copy()
        for i in range(4):
            for j in range(4):
                dphi[i] += coupling[i, j] * math.sin(phi[j] - phi[i] - psi[i, j])
        r = r + dt * dr
        phi = np.mod(phi + dt * dphi, TWO_PI)
        phi_l = np.where(phi < TWO_PI * d, phi / (2 * d), (phi + TWO_PI * (1 - 2 * d)) / (2 * (1 - d)))
        thetas[t] = r * np.cos(phi_l) + offset
    return r, phi, thetas


def test_scan_matches_float64_numpy_loop():
    # Same arithmetic in the same order up to the summation order of the coupling sum and libm vs XLA
    # sin/cos (each ~1 ulp); the dynamics contract (phase locking, radius relaxation), so differences stay
    # ~1e-13 over 2000 steps. 1e-10 leaves margin while catching any formula error (>= 1e-4).
    with jax.enable_x64(True):
        params = make_params(mu=(1.2, 1.2, 0.7, 0.7), omega=6.0, shifts=(0.38, 3.42, 3.32),
                             duty=(0.29, 0.73, 0.28, 0.69), gamma=3.0, coupling=5.0)
        start = cpg.init(params, 0.1)
        start = start._replace(phi=jnp.mod(start.phi + jnp.array([0.3, -0.2, 0.5, 1.0]), TWO_PI))
        dt, n = 0.01, 2000
        final, thetas = jax.jit(rollout, static_argnums=(2, 3))(params, start, dt, n)
        assert thetas.dtype == jnp.float64
        p = {k: np.asarray(v, np.float64) for k, v in params._asdict().items()}
        r_ref, phi_ref, th_ref = numpy_reference(
            p["mu"], p["omega"], p["psi"], p["duty"], p["offset"], p["coupling"], p["gamma"],
            np.asarray(start.r), np.asarray(start.phi), dt, n)
        np.testing.assert_allclose(thetas, th_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(final.r, r_ref, rtol=0, atol=1e-10)
        np.testing.assert_allclose(angle_diff(final.phi, phi_ref), 0.0, atol=1e-10)  # wrap-safe


def test_jit_vmap_over_params_equals_per_item():
    batch = [make_params(mu=(0.5, 0.5, 1.5, 1.5), omega=1.0, duty=(0.0, 0.3, 0.6, 0.9)),
             make_params(mu=(1.0, 1.0, 0.8, 0.8), omega=5.0, shifts=(1.19, 5.9, 1.4)),
             make_params(mu=(1.56, 1.56, 0.5, 0.5), omega=10.0, coupling=2.0, gamma=8.0)]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *batch)
    run = lambda p: rollout(p, cpg.init(p), 0.01, 300)
    final_b, th_b = jax.jit(jax.vmap(run))(stacked)
    assert th_b.shape == (3, 300, 4) and final_b.r.shape == (3, 4)
    for k, p in enumerate(batch):
        final, th = run(p)  # un-jitted, un-vmapped scan
        # float32; vmap/jit may fuse differently, so allow a few ulps of the O(1) angles.
        np.testing.assert_allclose(th_b[k], th, rtol=0, atol=1e-5)
        np.testing.assert_allclose(final_b.r[k], final.r, rtol=1e-5)


@pytest.mark.parametrize("duty,mu,omega,shifts,offset_deg", [
    (0.0, 0.5, 1.0, (0.0, 0.0, 0.0), -60.0),
    (0.9, 1.56, 10.0, (6.0, 6.0, 6.0), 60.0),
    (0.0, 1.56, 10.0, (0.0, 6.0, 0.0), 60.0),
    (0.9, 0.5, 1.0, (6.0, 0.0, 6.0), -60.0),
])
def test_float32_is_finite_at_table1_bounds(duty, mu, omega, shifts, offset_deg):
    params = make_params(mu=(mu,) * 4, omega=omega, shifts=shifts, duty=(duty,) * 4,
                         offset=(math.radians(offset_deg),) * 4, dtype=jnp.float32)
    final, thetas = jax.jit(rollout, static_argnums=(2, 3))(params, cpg.init(params), 0.01, 2000)
    assert thetas.dtype == jnp.float32 and final.phi.dtype == jnp.float32
    assert np.all(np.isfinite(thetas))
    phi = np.asarray(final.phi)
    assert np.all((phi >= 0) & (phi < TWO_PI))
    # |theta - offset| = r |cos| <= r, and r never overshoots sqrt(mu) from below (dt gamma mu < 1).
    assert np.max(np.abs(np.asarray(thetas) - math.radians(offset_deg))) <= math.sqrt(mu) * (1 + 1e-5)
    np.testing.assert_allclose(final.r, math.sqrt(mu), rtol=1e-5)


def test_output_is_eq3_at_known_points():
    # phi = 0 -> cos(0) = 1; phi = 2 pi d -> phi_L = pi -> cos = -1: theta = offset +- r.
    params = make_params(duty=(0.25, 0.5, 0.75, 0.1), offset=(0.1, -0.2, 0.3, 0.0))
    phi = jnp.array([0.0, math.pi, 1.5 * math.pi, 0.0])
    theta = cpg.output(params, cpg.CPGState(r=jnp.array([0.5, 0.6, 0.7, 0.8]), phi=phi))
    np.testing.assert_allclose(theta, [0.6, -0.8, -0.4, 0.8], atol=1e-6)
