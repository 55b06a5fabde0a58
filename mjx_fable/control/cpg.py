"""Central pattern generator: four coupled phase/amplitude oscillators (Massi et al. 2019, Eqs. 1-4).

One oscillator per hip, legs ordered as in Table 1: 1 = left front (LF), 2 = right front (RF),
3 = left hind (LH), 4 = right hind (RH). For leg i (after Gay et al. 2013)::

    dr_i/dt   = gamma (mu_i - r_i^2) r_i                                  (Eq. 1)
    dphi_i/dt = omega_i + sum_j w_ij sin(phi_j - phi_i - psi_ij)          (Eq. 2)
    theta_i   = r_i cos(phi_L,i) + o_i                                    (Eq. 3)
    phi_L,i   = phi_i / (2 d_i)                             if phi_i < 2 pi d_i
              = (phi_i + 2 pi (1 - 2 d_i)) / (2 (1 - d_i))  otherwise     (Eq. 4)

with phi_i taken mod 2 pi. Eq. 1 drives r to sqrt(mu) (so mu is an amplitude squared, rad^2); Eq. 2 locks
the phase differences phi_j - phi_i to psi_ij; Eq. 4 warps the phase so that the first half-cycle of the
cosine (theta going from its maximum to its minimum) lasts a fraction d of the period.

The coupling is all-to-all, w_ij = w for i != j and 0 on the diagonal. The desired differences psi come
from a chain of three shifts (Table 1's "phase shift leg 1-2 / 2-3 / 3-4"), see `locked_phases` and
`phase_matrix`: psi_ij = phi*_j - phi*_i for one vector phi* of locked phases. A psi built that way is
consistent (psi_ij + psi_jk = psi_ik), so the locked state exists and every coupling term vanishes there;
twelve independent psi_ij would in general be frustrated and the network would never lock.

Pure functions over explicit state: `init(params) -> CPGState` and
`step(params, state, dt) -> (state, theta)`. Dtypes follow the inputs (float32 by default, float64 works).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mjx_fable.robot import N_LEGS  # noqa: F401 (one oscillator per leg; cpg.N_LEGS for callers)

Array = jax.Array


DUTY_EPS = 0.01
"""Margin on the duty cycle: `phase_warp` clamps d to [DUTY_EPS, 1 - DUTY_EPS].

Eq. 4 divides by d and by 1 - d, and Table 1's lower bound for d is 0, so an unclamped warp would produce
inf/NaN at the edge of the search box. With the clamp, d = 0 behaves as d = 0.01 (a half-cycle of 1 % of
the period), which keeps the output finite and continuous in d.
"""


class CPGParams(NamedTuple):
    """Searchable/batchable CPG parameters (all jax arrays; batch by adding leading axes and vmap).

    Attributes:
        mu: shape=(4,), rad^2. Target squared amplitude of each hip (Eq. 1: r -> sqrt(mu)). Legs 1, 2 take the
            genome's front mu, legs 3, 4 the hind mu.
        omega: shape=(4,), rad/s. Intrinsic angular frequency (Eq. 2); the genome gives one value for all
            legs.
        psi: shape=(4, 4), rad. Desired phase differences psi_ij = phi*_j - phi*_i (Eq. 2); build it with
            `phase_matrix(locked_phases(...))` so that it is consistent.
        duty: shape=(4,), dimensionless. Duty cycle d of Eq. 4 (clamped to [DUTY_EPS, 1 - DUTY_EPS]).
        offset: shape=(4,), rad. Offset o of Eq. 3 (Table 1 gives degrees: convert before building this).
        coupling: shape=(), 1/s. Coupling gain w; w_ij = w for i != j, 0 for i == j.
        gamma: shape=(), 1/(rad^2 s). Radius convergence gain of Eq. 1.
    """

    mu: Array
    omega: Array
    psi: Array
    duty: Array
    offset: Array
    coupling: Array
    gamma: Array


class CPGState(NamedTuple):
    """Evolving oscillator state.

    Attributes:
        r: shape=(4,), rad. Oscillator radius (amplitude of theta around the offset).
        phi: shape=(4,), rad. Oscillator phase, wrapped to [0, 2 pi).
    """

    r: Array
    phi: Array


def _wrap(phi: Array) -> Array:
    """phi mod 2 pi in [0, 2 pi), also where rounding of the mod lands exactly on 2 pi."""
    two_pi = jnp.asarray(2.0 * jnp.pi, phi.dtype)
    wrapped = jnp.mod(phi, two_pi)
    return jnp.where(wrapped >= two_pi, wrapped - two_pi, wrapped)


def locked_phases(delta12, delta23, delta34) -> Array:
    """Locked phases phi* of the four legs from the chain of three phase shifts (Table 1).

    Args:
        delta12, delta23, delta34: shape=(), rad. Phase shifts leg 1-2, leg 2-3, leg 3-4.

    Returns:
        shape=(4,), rad: phi* = [0, d12, d12 + d23, d12 + d23 + d34] (not wrapped; only differences and their
        sines are used).
    """
    d12, d23, d34 = jnp.asarray(delta12), jnp.asarray(delta23), jnp.asarray(delta34)
    return jnp.stack([jnp.zeros_like(d12 + d23 + d34), d12, d12 + d23, d12 + d23 + d34])


def phase_matrix(phi_star: Array) -> Array:
    """Desired phase differences of Eq. 2 from a vector of locked phases.

    Args:
        phi_star: shape=(4,), rad. Locked phases (see `locked_phases`).

    Returns:
        shape=(4, 4), rad: psi[i, j] = phi_star[j] - phi_star[i]. Antisymmetric, zero diagonal and
        consistent: psi_ij + psi_jk = psi_ik, so the state phi = phi* + c zeroes every coupling term.
    """
    phi_star = jnp.asarray(phi_star)
    return phi_star[None, :] - phi_star[:, None]


def init(params: CPGParams, r0: float | Array = 0.1) -> CPGState:
    """Initial state: radius r0 on every leg, phases already at the locked pattern.

    Args:
        params: CPG parameters; `params.psi` gives the starting phases phi_j = psi_0j (= phi*_j - phi*_0).
        r0: scalar or shape=(4,), rad. Initial radius; must be > 0 (r = 0 is a fixed point of Eq. 1).

    Returns:
        CPGState with r shape=(4,) in the dtype of `params.mu` and phi = psi[0] wrapped to [0, 2 pi).
    """
    mu = jnp.asarray(params.mu)
    r = jnp.broadcast_to(jnp.asarray(r0, mu.dtype), mu.shape)
    phi = _wrap(jnp.asarray(params.psi)[..., 0, :].astype(mu.dtype))
    return CPGState(r=r, phi=phi)


def phase_warp(phi: Array, duty: Array) -> Array:
    """Duty-cycle phase filter phi_L of Eq. 4.

    Maps [0, 2 pi) monotonically onto [0, 2 pi): [0, 2 pi d) onto [0, pi) and [2 pi d, 2 pi) onto [pi, 2 pi).
    The two branches meet at phi = 2 pi d (both give pi) and phi_L -> 2 pi as phi -> 2 pi, so cos(phi_L) is
    continuous over the whole period. The duty cycle is clamped to [DUTY_EPS, 1 - DUTY_EPS] first, because
    Eq. 4 divides by d and 1 - d and Table 1 allows d = 0.

    Args:
        phi: rad, in [0, 2 pi) (any shape broadcastable with duty).
        duty: dimensionless duty cycle d.

    Returns:
        phi_L, rad, same shape as the broadcast of phi and duty.
    """
    phi = jnp.asarray(phi)
    d = jnp.clip(jnp.asarray(duty, phi.dtype), DUTY_EPS, 1.0 - DUTY_EPS)
    two_pi = 2.0 * jnp.pi
    first = phi / (2.0 * d)
    second = (phi + two_pi * (1.0 - 2.0 * d)) / (2.0 * (1.0 - d))
    return jnp.where(phi < two_pi * d, first, second)


def output(params: CPGParams, state: CPGState) -> Array:
    """Hip reference angle of Eqs. 3-4, theta = r cos(phi_L) + offset.

    Args:
        params: CPG parameters (uses duty and offset).
        state: current state.

    Returns:
        shape=(4,), rad. Not clipped: the rollout clips theta to the joint range.
    """
    return state.r * jnp.cos(phase_warp(state.phi, params.duty)) + params.offset


def step(params: CPGParams, state: CPGState, dt) -> tuple[CPGState, Array]:
    """One explicit Euler step of Eqs. 1-2 over dt, then the output of Eqs. 3-4 at the new state.

        r'   = r + dt gamma (mu - r^2) r
        phi' = (phi + dt (omega + sum_j w_ij sin(phi_j - phi_i - psi_ij))) mod 2 pi

    Euler keeps sqrt(mu) as an exact fixed point of the discrete radius map. Linearised about the locked
    limit cycle, the radius error decays at rate 2 gamma mu and the phase differences at rate 4 w (four
    all-to-all oscillators), so the scheme is stable for dt < 1 / (gamma mu) and dt < 1 / (2 w): about
    0.1 s for the paper's ranges, far above the control period.

    Args:
        params: CPG parameters.
        state: current state.
        dt: scalar, s. Step length.

    Returns:
        (new_state, theta) with theta shape=(4,), rad, computed by `output` from new_state.
    """
    r, phi = state.r, state.phi
    dr = params.gamma * (params.mu - r * r) * r  # Eq. 1
    n = phi.shape[-1]
    w = params.coupling * (1.0 - jnp.eye(n, dtype=phi.dtype))  # w_ij = w off the diagonal
    error = phi[None, :] - phi[:, None] - params.psi  # [i, j] = phi_j - phi_i - psi_ij
    dphi = params.omega + jnp.sum(w * jnp.sin(error), axis=-1)  # Eq. 2
    new_state = CPGState(r=r + dt * dr, phi=_wrap(phi + dt * dphi))
    return new_state, output(params, new_state)
