"""Locally Weighted Projection Regression (LWPR) with a fixed number of receptive fields, in pure JAX.

A port of the incremental algorithm of Vijayakumar, D'Souza & Schaal (2005, Neural Computation 17:2602)
as the reference C library of Klanke, Vijayakumar & Schaal (JMLR 2008, version 1.2.6) computes it,
step by step as written down in ``docs/lwpr_algorithm.md`` (section numbers "§" below refer to it).

The library grows a list of receptive fields (RFs); here a model has ``K = config.max_rfs`` preallocated
slots and ``R = n_in`` projection directions per slot (the library never uses more than ``n_in``).
Active RFs sit compactly in slots ``0 .. n_rfs-1`` in the library's storage order: creation appends,
pruning moves the last RF into the gap. When all K slots are taken, a creation is dropped and counted in
``state.n_overflow``; until that happens the numbers are the library's (float64 parity to ~1e-12).

Pure functions over a typed state, in the style of an optax ``init``/``update`` pair::

    state = lwpr.init(config, jnp.float32)
    state, y_fit, w_max = lwpr.update(config, state, x, y)      # one training sample
    state, y_fit, w_max, origin = lwpr.update_with_origin(config, state, x, y)  # + where fields went
    y, activations = lwpr.predict(config, state, x)              # Eq. 7 and the p_k of Eq. 5
    y, conf = lwpr.predict_conf(config, state, x)
    y, weights = lwpr.predict_weights(config, state, x)          # the modified library's (y, weights)

None of them branches on data or calls ``jit``: wrap them in one ``jax.jit`` at the outer boundary, and
``vmap`` over models (a batched ``state``) or inputs as needed. ``config`` is static (hashable) and is
read at trace time only; ``replay`` is the offline entry point and jits internally.

One output dimension per model (the library's sub-models are independent; stack models for more).
"""


import dataclasses
import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

KERNELS = ("Gaussian", "BiSquare")

# Hard-wired constants of the library (§1).
_W_GATE = 0.001  # an RF is updated only if its activation exceeds this
_TINY = 1e-10  # regulariser used by the library in several places
_U_NORM2_MIN = 1e-24  # a projection direction is renormalised only above this squared norm


def _as_matrix(name: str, value, n: int) -> tuple[tuple[float, ...], ...]:
    """Scalar (times I), length-n diagonal or n x n matrix -> hashable n x n tuple of floats."""
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = float(a) * np.eye(n)
    elif a.ndim == 1:
        if a.shape != (n,):
            raise ValueError(f"{name}: a diagonal must have n_in = {n} entries, got shape {a.shape}")
        a = np.diag(a)
    elif a.shape != (n, n):
        raise ValueError(f"{name}: expected a scalar, ({n},) or ({n}, {n}), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be finite")
    return tuple(tuple(float(v) for v in row) for row in a)


@dataclasses.dataclass(frozen=True)
class LWPRConfig:
    """Static LWPR configuration: the library's parameters under its own names and defaults (§1).

    Matrices (``init_D``, ``init_alpha``) accept a scalar (times the identity for ``init_D``, every
    element for ``init_alpha``, as the library's setters do), a diagonal or a full ``n_in x n_in``
    matrix; they are stored as nested tuples so that the config is hashable (usable as a static
    ``jit`` argument). ``norm_in`` accepts a scalar or one value per input.

    Attributes:
      n_in: input dimension N (also the number of PLS directions R per field).
      max_rfs: capacity K, the number of preallocated receptive-field slots.
      init_D: distance metric of a fresh RF (symmetric positive definite), default 25·I.
      init_alpha: initial learning rates of the Cholesky factor M, default 50.
      w_gen: create an RF if the largest activation is <= w_gen, in (0, 1).
      w_prune: prune if the second largest activation is > w_prune; the library's 1.0 disables pruning.
      init_lambda, final_lambda, tau_lambda: forgetting-factor schedule of a PLS direction (§3.7).
      init_S2: initial SSs2 of a direction.
      add_threshold: MSE-ratio threshold for adding a PLS direction (§3.6).
      penalty: distance-metric regularisation; the library uses penalty / n_in.
      meta, meta_rate: IDBD learning-rate adaptation (§3.5 step 5).
      diag_only: learn only the diagonal of M.
      update_D: learn the distance metric at all.
      kernel: "Gaussian" or "BiSquare".
      norm_in, norm_out: inputs are divided by norm_in, the target by norm_out; predictions are
        multiplied back by norm_out.
      update_chunk: how ``update`` computes the fields' updates (not a library parameter; the
        arithmetic is the same either way, to float rounding): 0 (default) every slot, keeping the gated
        ones; m > 0 only the active slots 0 .. n_rfs-1, m at a time, as many passes as the batch's
        largest field count needs (`_update_gated`). Measured no faster on the CPU at K = 32
        (docs/performance.md, "The LWPR update").
    """

    n_in: int
    max_rfs: int = 64
    init_D: float | Sequence = 25.0
    init_alpha: float | Sequence = 50.0
    w_gen: float = 0.1
    w_prune: float = 1.0
    init_lambda: float = 0.999
    final_lambda: float = 0.99999
    tau_lambda: float = 0.9999
    init_S2: float = 1e-10
    add_threshold: float = 0.5
    penalty: float = 1e-6
    meta: bool = False
    meta_rate: float = 250.0
    diag_only: bool = True
    update_D: bool = True
    kernel: str = "Gaussian"
    norm_in: float | Sequence = 1.0
    norm_out: float = 1.0
    update_chunk: int = 0

    def __post_init__(self):
        def check(ok: bool, field: str, msg: str):
            if not ok:
                raise ValueError(f"LWPRConfig.{field}: {msg}")

        check(isinstance(self.n_in, int) and not isinstance(self.n_in, bool) and self.n_in >= 1,
              "n_in", f"must be an int >= 1, got {self.n_in!r}")
        check(isinstance(self.max_rfs, int) and not isinstance(self.max_rfs, bool)
              and self.max_rfs >= 1, "max_rfs", f"must be an int >= 1, got {self.max_rfs!r}")
        n = self.n_in
        init_d = _as_matrix("LWPRConfig.init_D", self.init_D, n)
        d = np.asarray(init_d)
        check(np.allclose(d, d.T, rtol=0.0, atol=1e-12 * max(1.0, np.abs(d).max())),
              "init_D", "must be symmetric")
        check(bool(np.all(np.linalg.eigvalsh(d) > 0.0)), "init_D",
              f"must be positive definite, eigenvalues {np.linalg.eigvalsh(d).tolist()}")
        object.__setattr__(self, "init_D", init_d)
        a = np.asarray(self.init_alpha, dtype=np.float64)
        alpha = (_as_matrix("LWPRConfig.init_alpha", np.full((n, n), float(a)), n) if a.ndim == 0
                 else _as_matrix("LWPRConfig.init_alpha", a, n))
        check(bool(np.all(np.asarray(alpha) > 0.0)), "init_alpha", "all learning rates must be > 0")
        object.__setattr__(self, "init_alpha", alpha)
        norm_in = np.broadcast_to(np.asarray(self.norm_in, dtype=np.float64), (n,)) \
            if np.ndim(self.norm_in) == 0 else np.asarray(self.norm_in, dtype=np.float64)
        check(norm_in.shape == (n,), "norm_in", f"must be a scalar or have {n} entries")
        check(bool(np.all(norm_in > 0.0)) and bool(np.all(np.isfinite(norm_in))), "norm_in",
              "must be finite and > 0")
        object.__setattr__(self, "norm_in", tuple(float(v) for v in norm_in))

        def num(field: str) -> float:
            v = getattr(self, field)
            check(isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)
                  and math.isfinite(float(v)), field, f"must be a finite number, got {v!r}")
            object.__setattr__(self, field, float(v))
            return float(v)

        check(0.0 < num("w_gen") < 1.0, "w_gen", f"must lie in (0, 1), got {self.w_gen}")
        check(0.0 < num("w_prune") <= 1.0, "w_prune", f"must lie in (0, 1], got {self.w_prune}")
        for field in ("init_lambda", "final_lambda"):
            check(0.0 < num(field) <= 1.0, field, f"must lie in (0, 1], got {getattr(self, field)}")
        check(0.0 <= num("tau_lambda") <= 1.0, "tau_lambda",
              f"must lie in [0, 1], got {self.tau_lambda}")
        check(num("init_S2") > 0.0, "init_S2", f"must be > 0, got {self.init_S2}")
        check(num("add_threshold") > 0.0, "add_threshold", f"must be > 0, got {self.add_threshold}")
        check(num("penalty") >= 0.0, "penalty", f"must be >= 0, got {self.penalty}")
        check(num("meta_rate") > 0.0, "meta_rate", f"must be > 0, got {self.meta_rate}")
        check(num("norm_out") > 0.0, "norm_out", f"must be > 0, got {self.norm_out}")
        for field in ("meta", "diag_only", "update_D"):
            check(isinstance(getattr(self, field), (bool, np.bool_)), field,
                  f"must be a bool, got {getattr(self, field)!r}")
            object.__setattr__(self, field, bool(getattr(self, field)))
        check(self.kernel in KERNELS, "kernel", f"must be one of {KERNELS}, got {self.kernel!r}")
        check(isinstance(self.update_chunk, (int, np.integer)) and not isinstance(self.update_chunk, bool)
              and self.update_chunk >= 0, "update_chunk", f"must be an int >= 0, got {self.update_chunk!r}")
        object.__setattr__(self, "update_chunk", int(self.update_chunk))

    @property
    def init_nreg(self) -> int:
        """Projection directions of a fresh RF: min(2, n_in) (§3.9)."""
        return min(2, self.n_in)


class ReceptiveFields(NamedTuple):
    """K receptive-field slots (leading axis K), R = N directions each (direction r = row r)."""

    c: jax.Array  # shape=(K, N): centre
    mean_x: jax.Array  # shape=(K, N): weighted input mean (the regression's origin)
    var_x: jax.Array  # shape=(K, N): weighted input variance (statistics only)
    D: jax.Array  # shape=(K, N, N): distance metric D = MᵀM
    M: jax.Array  # shape=(K, N, N): upper-triangular Cholesky factor of D
    alpha: jax.Array  # shape=(K, N, N): learning rates of M
    b: jax.Array  # shape=(K, N, N): log learning rates (meta), upper triangle
    h: jax.Array  # shape=(K, N, N): IDBD memory traces (meta), upper triangle
    beta0: jax.Array  # shape=(K,): offset
    SSp: jax.Array  # shape=(K,)
    sum_e2: jax.Array  # shape=(K,)
    w: jax.Array  # shape=(K,): activation at the last update (0 if not updated)
    trustworthy: jax.Array  # shape=(K,), bool
    nreg: jax.Array  # shape=(K,), int32: active PLS directions
    U: jax.Array  # shape=(K, R, N): projection directions
    P: jax.Array  # shape=(K, R, N): loadings
    SXresYres: jax.Array  # shape=(K, R, N)
    SSXres: jax.Array  # shape=(K, R, N)
    beta: jax.Array  # shape=(K, R): regression coefficients
    SSs2: jax.Array  # shape=(K, R)
    SSYres: jax.Array  # shape=(K, R)
    H: jax.Array  # shape=(K, R)
    r: jax.Array  # shape=(K, R)
    sum_w: jax.Array  # shape=(K, R)
    sum_e_cv2: jax.Array  # shape=(K, R)
    n_data: jax.Array  # shape=(K, R): forgotten count of updates
    lam: jax.Array  # shape=(K, R): forgetting factor lambda
    s: jax.Array  # shape=(K, R): projections of the last update


class LWPRState(NamedTuple):
    """State of one LWPR model; batch models by adding a leading axis to every leaf (vmap)."""

    rfs: ReceptiveFields
    n_rfs: jax.Array  # shape=(), int32: active slots 0 .. n_rfs-1
    n_overflow: jax.Array  # shape=(), int32: updates whose field creation was dropped (all K slots taken); one
    # uncovered region counts again at every visit, so this counts dropped attempts, not missing fields
    n_pruned: jax.Array  # shape=(), int32: RFs removed by pruning (the library's n_pruned)
    n_updates: jax.Array  # shape=(), int32: training samples seen


def _fresh_rf(config: LWPRConfig, xn, yn, D, M, alpha, beta0, nreg) -> ReceptiveFields:
    """One RF as the library initialises it (§3.9 'in both cases'; inactive directions as in §3.6)."""
    n = config.n_in
    dtype = xn.dtype
    upper = jnp.triu(jnp.ones((n, n), bool))
    active_dir = jnp.arange(n) < nreg
    zeros_rn = jnp.zeros((n, n), dtype)
    zeros_r = jnp.zeros((n,), dtype)
    eye = jnp.eye(n, dtype=dtype)
    return ReceptiveFields(
        c=xn, mean_x=jnp.zeros_like(xn), var_x=jnp.zeros_like(xn), D=D, M=M, alpha=alpha,
        b=jnp.where(upper, jnp.log(alpha + _TINY), 0.0), h=zeros_rn,
        beta0=beta0, SSp=jnp.zeros((), dtype), sum_e2=jnp.zeros((), dtype), w=jnp.zeros((), dtype),
        trustworthy=jnp.zeros((), bool), nreg=jnp.asarray(nreg, jnp.int32),
        U=eye, P=eye, SXresYres=zeros_rn, SSXres=zeros_rn, beta=zeros_r,
        SSs2=jnp.full((n,), config.init_S2, dtype), SSYres=zeros_r, H=zeros_r, r=zeros_r,
        sum_w=jnp.full((n,), _TINY, dtype), sum_e_cv2=zeros_r,
        # A fresh RF's directions start at n_data = 1e-10, a direction added later at 0 (§3.6, §3.9).
        n_data=jnp.where(active_dir, _TINY, 0.0).astype(dtype),
        lam=jnp.full((n,), config.init_lambda, dtype), s=zeros_r)


def _init_matrices(config: LWPRConfig, dtype):
    init_d = np.asarray(config.init_D)
    init_m = np.linalg.cholesky(init_d).T  # upper factor: init_D = MᵀM
    return (jnp.asarray(init_d, dtype), jnp.asarray(init_m, dtype),
            jnp.asarray(np.asarray(config.init_alpha), dtype))


class Hyper(NamedTuple):
    """The creation hyper-parameters of ``update`` as arrays, so that a batch of models can differ in
    them under one ``vmap`` (an ablation grid). ``update(..., hyper=None)`` reads them from the config,
    which is the library's behaviour; `hyper_from` builds them from scalars.

    w_gen: () create a field where no activation exceeds this. init_D, init_M, init_alpha: (N, N) the
    distance metric of a fresh field, its upper Cholesky factor (init_D = MᵀM) and the learning rates
    of M. capacity: () int32, fields allowed (<= max_rfs; the slots beyond it stay empty, and an update
    that wants a field there counts as overflow, as at max_rfs).
    """

    w_gen: jax.Array
    init_D: jax.Array
    init_M: jax.Array
    init_alpha: jax.Array
    capacity: jax.Array


def config_hyper(config: LWPRConfig, dtype=jnp.float32) -> Hyper:
    """The config's own hyper-parameters as arrays (what ``update`` uses when given none)."""
    d, m, alpha = _init_matrices(config, dtype)
    return Hyper(jnp.asarray(config.w_gen, dtype), d, m, alpha, jnp.asarray(config.max_rfs, jnp.int32))


def hyper_from(config: LWPRConfig, w_gen, init_D, init_alpha, capacity=None, dtype=jnp.float32) -> Hyper:
    """Hyper-parameters from (traceable) scalars: init_D times the identity, init_alpha in every element,
    as the library's scalar setters do; capacity defaults to max_rfs. Values are not checked here (they
    may be traced): w_gen in (0, 1), init_D > 0, init_alpha > 0 and 1 <= capacity <= max_rfs are the
    caller's to keep (mjx_fable.control.cerebellum.hyper checks concrete ones)."""
    n = config.n_in
    eye = jnp.eye(n, dtype=dtype)
    init_D = jnp.asarray(init_D, dtype)
    cap = config.max_rfs if capacity is None else capacity
    return Hyper(jnp.asarray(w_gen, dtype), init_D * eye, jnp.sqrt(init_D) * eye,
                 jnp.full((n, n), init_alpha, dtype), jnp.asarray(cap, jnp.int32))


def _check_dtype(dtype):
    dtype = jnp.dtype(dtype)
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"dtype must be a floating type, got {dtype}")
    if jax.dtypes.canonicalize_dtype(dtype) != dtype:
        raise ValueError(f"dtype {dtype} is not available: enable jax_enable_x64 for float64")
    return dtype


def init(config: LWPRConfig, dtype=jnp.float32) -> LWPRState:
    """An empty model: K slots filled with pristine RFs, none active."""
    dtype = _check_dtype(dtype)
    d, m, alpha = _init_matrices(config, dtype)
    empty = _fresh_rf(config, jnp.zeros((config.n_in,), dtype), jnp.zeros((), dtype), d, m, alpha,
                      jnp.zeros((), dtype), config.init_nreg)
    rfs = jax.tree.map(lambda a: jnp.broadcast_to(a, (config.max_rfs,) + a.shape), empty)
    zero = jnp.zeros((), jnp.int32)
    return LWPRState(rfs=rfs, n_rfs=zero, n_overflow=zero, n_pruned=zero, n_updates=zero)


def _kernel(config: LWPRConfig, rfs: ReceptiveFields, xn):
    """Activations w, dw/dq and d2w/dq2 of every slot at xn, q = (x-c)ᵀD(x-c) (§3.1, Eq. 5)."""
    xc = xn - rfs.c
    # Products and a sum, not an einsum: XLA makes the einsum two batched dots, slow on the CPU.
    q = jnp.sum(xc[:, :, None] * rfs.D * xc[:, None, :], axis=(1, 2))
    if config.kernel == "Gaussian":
        w = jnp.exp(-0.5 * q)
        return w, -0.5 * w, 0.25 * w
    t = 1.0 - 0.25 * q
    inside = t >= 0.0
    return (jnp.where(inside, t * t, 0.0), jnp.where(inside, -0.5 * t, 0.0),
            jnp.where(inside, 0.125, 0.0).astype(q.dtype))


def _pick(v, onehot):
    """v[r] for a one-hot (possibly all-false, giving 0) boolean mask over r."""
    return jnp.sum(jnp.where(onehot, v, 0.0), axis=-1)


def _safe_div(num, den):
    """num / den where den != 0, else 0 (only reached where the library would produce inf/NaN)."""
    ok = den != 0.0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _projections(U, P, z, active_dir):
    """s_r = u_rᵀz_r with z_{r+1} = z_r - p_r s_r (§3.4 step 1); returns s (R,) and z_r (R, N)."""
    s, zs = [], []
    for r in range(U.shape[0]):
        s_r = jnp.where(active_dir[r], jnp.sum(U[r] * z), 0.0)
        s.append(s_r)
        zs.append(z)
        z = z - P[r] * s_r
    return jnp.stack(s), jnp.stack(zs)


def _distance_metric(config, rf, new, xn, w, dw, ddw, s_new, e, e_cv_star, ok, use_last, last, prev):
    """Leave-one-out gradient step on M with optional IDBD (§3.5); returns M, D, alpha, b, h, H, r."""
    n = config.n_in
    dtype = xn.dtype
    gamma2 = 2.0 * config.penalty / n
    if config.diag_only:
        elems = jnp.eye(n, dtype=bool)
    else:
        elems = jnp.triu(jnp.ones((n, n), bool))
    M, D = rf.M, rf.D
    ssq = new.SSs2
    h_lev = w * jnp.sum(jnp.where(ok, s_new * s_new / ssq, 0.0))
    W = new.sum_w[0]
    E = jnp.where(rf.nreg == 1, new.sum_e_cv2[0],
                  jnp.where(use_last, _pick(new.sum_e_cv2, last), _pick(new.sum_e_cv2, prev)))
    T = jnp.minimum(1.0, (new.sum_e2 / (E + _TINY)) ** 4)
    Ps = jnp.where(ok, s_new / ssq, 0.0)
    Pse = e * Ps
    dJ1dw = (-E / W + e_cv_star ** 2 - jnp.sum(2.0 * Pse * rf.H + 2.0 * Ps * Ps * rf.r)) / W
    dx = xn - rf.c
    if config.diag_only:
        a = 2.0 * jnp.diag(M)
        dwdM = jnp.diag(dx * dx * a * dw)
        dJ2dM = jnp.diag(gamma2 * jnp.diag(D) * a)
    else:
        dqdM = 2.0 * jnp.outer(M @ dx, dx)  # [n, m] = 2 dx_m sum_{i>=n} M_ni dx_i
        dwdM = dqdM * dw
        dJ2dM = 2.0 * gamma2 * (M @ D)
    max_m = jnp.max(jnp.where(elems, jnp.abs(M), 0.0))
    G = (w / W) * dJ2dM + dJ1dw * dwdM
    alpha, b, h = rf.alpha, rf.b, rf.h
    if config.meta:
        if config.diag_only:
            d2wdM2 = jnp.diag(ddw * (dx * dx * a) ** 2 + 2.0 * dw * dx * dx)
            d2J2dM2 = jnp.diag(gamma2 * (2.0 * jnp.diag(D) + a * a))
        else:
            d2wdM2 = ddw * dqdM ** 2 + 2.0 * dw * (dx * dx)[None, :]
            d2J2dM2 = 2.0 * gamma2 * (jnp.diag(D)[None, :] + jnp.sum(M * M, axis=1)[:, None] + M * M)
        sPse = jnp.sum(s_new * Pse)
        d2J1dw2 = (2.0 * (e * e * h_lev / w - e_cv_star ** 2 / W) + E / W ** 2
                   + jnp.sum(4.0 * (Pse / W + Ps * sPse) * rf.H)) / W
        d2JdM2 = (w / W) * d2J2dM2 + d2wdM2 * dJ1dw + dwdM ** 2 * d2J1dw2
        delta = jnp.clip(config.meta_rate * T * G * h, -0.1, 0.1)
        b = jnp.where(elems, jnp.clip(b - delta, -10.0, 10.0), b)
        alpha = jnp.where(elems, jnp.exp(b), alpha)
        h = jnp.where(elems, h * jnp.maximum(0.0, 1.0 - alpha * d2JdM2 * T) - alpha * T * G, h)
    step = alpha * T * G
    too_big = elems & (step > 0.1 * max_m)  # one-sided guard (§3.5 step 6)
    alpha = jnp.where(too_big, 0.5 * alpha, alpha)
    M = jnp.where(elems & ~too_big, M - step, M)
    if config.diag_only:
        D = jnp.where(jnp.eye(n, dtype=bool), jnp.diag(jnp.diag(M) ** 2), D)
    else:
        D = M.T @ M
    one_minus_h = 1.0 - h_lev
    H = jnp.where(ok, rf.lam * rf.H + _safe_div(w, one_minus_h) * s_new * e_cv_star * T, rf.H)
    rr = jnp.where(ok, rf.lam * rf.r
                   + _safe_div(w * w * e_cv_star ** 2, one_minus_h) * s_new * s_new * T, rf.r)
    gate = ok[0]  # 'if not ok_1 return': nothing changes
    pick = lambda a_new, a_old: jnp.where(gate, a_new, a_old)
    return (pick(M, rf.M), pick(D, rf.D), pick(alpha, rf.alpha), pick(b, rf.b), pick(h, rf.h),
            pick(H, rf.H), pick(rr, rf.r))


def _update_rf(config: LWPRConfig, rf: ReceptiveFields, xn, yn, w, dw, ddw):
    """One RF's update with activation w (§3.3-3.7), computed as if gated in; returns (rf, yp_rf)."""
    n = config.n_in
    idx = jnp.arange(n)
    active_dir = idx < rf.nreg
    last = idx == rf.nreg - 1
    prev = idx == rf.nreg - 2
    lam = rf.lam
    n_data_last, lam_last = _pick(rf.n_data, last), _pick(lam, last)
    n_data_1, lam_1 = rf.n_data[0], lam[0]
    masked = lambda a_new, a_old: jnp.where(
        active_dir.reshape(active_dir.shape + (1,) * (a_new.ndim - 1)), a_new, a_old)

    # §3.3 weighted means.
    swl = rf.sum_w[0] * lam_1
    sw = swl + w
    mean_x = (swl * rf.mean_x + w * xn) / sw
    xt = xn - mean_x
    var_x = (swl * rf.var_x + w * xt * xt) / sw
    beta0 = (swl * rf.beta0 + w * yn) / sw
    yt = yn - beta0

    # §3.4 incremental PLS with the old U, P, beta.
    s, Z = _projections(rf.U, rf.P, xt, active_dir)
    e_cv = yt - jnp.cumsum(rf.beta * s)
    sum_w = masked(lam * rf.sum_w + w, rf.sum_w)
    t = jnp.concatenate([yt[None], e_cv[:-1]])
    SXresYres = masked((0.9 + 0.1 * lam)[:, None] * rf.SXresYres + (w * t)[:, None] * Z,
                       rf.SXresYres)
    norm2 = jnp.sum(SXresYres * SXresYres, axis=1)
    renorm = active_dir & (norm2 > _U_NORM2_MIN)
    U = jnp.where(renorm[:, None], SXresYres / jnp.sqrt(jnp.where(renorm, norm2, 1.0))[:, None],
                  rf.U)
    SSs2 = masked(lam * rf.SSs2 + w * s * s, rf.SSs2)
    SSYres = masked(lam * rf.SSYres + w * s * t, rf.SSYres)
    SSXres = masked(lam[:, None] * rf.SSXres + (w * s)[:, None] * Z, rf.SSXres)
    beta = masked(_safe_div(SSYres, SSs2), rf.beta)
    P = masked(_safe_div(SSXres, SSs2[:, None]), rf.P)
    SSp = lam_last * rf.SSp + jnp.sum(jnp.where(active_dir, _safe_div((w * s) ** 2, SSs2), 0.0))
    s_new, _ = _projections(U, P, xt, active_dir)
    use_last = n_data_last > 2 * n  # the last direction counts once it has enough data
    y_hat = jnp.sum(jnp.where(active_dir & (use_last | ~last), beta * s_new, 0.0))
    e_cv_star = jnp.where(use_last, _pick(e_cv, last),
                          jnp.where(rf.nreg >= 2, _pick(e_cv, prev), yt))
    e = yt - y_hat
    track_err = n_data_1 * (1.0 - lam_1) > 0.1
    sum_e2 = jnp.where(track_err, lam_last * rf.sum_e2 + w * e * e, rf.sum_e2)
    sum_e_cv2 = jnp.where(track_err & active_dir, lam * rf.sum_e_cv2 + w * e_cv * e_cv,
                          rf.sum_e_cv2)
    yp_rf = y_hat + beta0
    trustworthy = rf.trustworthy | (n_data_1 > 2 * n)
    new = rf._replace(mean_x=mean_x, var_x=var_x, beta0=beta0, sum_w=sum_w, SXresYres=SXresYres,
                      U=U, SSs2=SSs2, SSYres=SSYres, SSXres=SSXres, beta=beta, P=P, SSp=SSp,
                      s=jnp.where(active_dir, s_new, rf.s), sum_e2=sum_e2, sum_e_cv2=sum_e_cv2,
                      trustworthy=trustworthy, w=w)

    # §3.5 distance metric.
    if config.update_D:
        ok = active_dir & (rf.n_data * (1.0 - lam_1) > 0.1)
        M, D, alpha, b, h, H, rr = _distance_metric(config, rf, new, xn, w, dw, ddw, s_new, e,
                                                    e_cv_star, ok, use_last, last, prev)
        new = new._replace(M=M, D=D, alpha=alpha, b=b, h=h, H=H, r=rr)

    # §3.6 add a PLS direction (the slot's inactive directions are pristine, so this is a count).
    mse = sum_e_cv2 / sum_w + _TINY
    add = ((rf.nreg < n) & (_pick(mse, last) < config.add_threshold * _pick(mse, prev))
           & (n_data_last > 0.99 * n_data_1) & (n_data_last * (1.0 - lam_last) > 0.5))
    nreg = rf.nreg + add.astype(jnp.int32)

    # §3.7 counts and forgetting of every direction below the new nreg.
    counted = idx < nreg
    tau = config.tau_lambda
    new = new._replace(
        nreg=nreg, SSp=jnp.where(add, 0.0, new.SSp),
        n_data=jnp.where(counted, lam * rf.n_data + 1.0, rf.n_data),
        lam=jnp.where(counted, tau * lam + config.final_lambda * (1.0 - tau), lam))
    return new, yp_rf


def _update_dense(config: LWPRConfig, rfs: ReceptiveFields, xn, yn, w, dw, ddw, gated):
    """`_update_rf` of all K slots, the gated ones kept: (rfs, yp_rf), yp_rf (K,) 0 where not gated."""
    new, yp_rf = jax.vmap(_update_rf, in_axes=(None, 0, None, None, 0, 0, 0))(config, rfs, xn, yn, w, dw, ddw)
    keep = lambda u, v: jnp.where(gated.reshape(gated.shape + (1,) * (u.ndim - 1)), u, v)  # noqa: E731
    return jax.tree.map(keep, new, rfs), jnp.where(gated, yp_rf, 0.0)


def _prefix_map(fn, m: int, carry, extra, shared, n_rfs):
    """carry[j] <- fn(carry[j], extra[j], shared) for the slots j < the largest n_rfs, m slots at a time.

    Every leaf of ``carry`` and ``extra`` has the slot axis K first, ``shared`` none; ``fn`` maps one
    model's chunk (leading axis m) to the chunk's new carry. Active fields sit in slots 0 .. n_rfs-1, so
    the passes cover every field; slots beyond the largest n_rfs keep their carry, which is what the
    dense path leaves there when ``fn`` keeps inactive slots as they are.

    Under ``vmap`` the pass count is the batch's largest, not each model's: a ``custom_vmap`` rule
    hands each vmap's axis to the core as one more leading operand axis, so the loop bound and its
    slice offsets stay unbatched (plain contiguous slices; a batched ``while_loop`` would select over the
    whole carry each pass and turn the slices into gathers).
    """
    return _prefix_op(fn, m)(carry, extra, shared, jnp.asarray(n_rfs))


def _prefix_op(fn, m: int):
    """The batched core of `_prefix_map` for (fn, m): every operand has the same leading batch axes
    (as many as ``n_rfs`` has), the slot axis next in ``carry`` and ``extra``."""

    def core(carry, extra, shared, n_rfs):
        nb = n_rfs.ndim
        k = jax.tree.leaves(carry)[0].shape[nb]
        mm = min(m, k)
        n_pass = (jnp.max(n_rfs) + mm - 1) // mm
        lane = jnp.arange(mm)
        chunk_fn = jax.vmap(fn, in_axes=(0, 0, None))
        for _ in range(nb):
            chunk_fn = jax.vmap(chunk_fn)

        def one_pass(p, carry):
            # The last pass is moved back to fit inside K; its lanes below p * mm were done already.
            start = jnp.minimum(p * mm, k - mm)
            cut = lambda a: jax.lax.dynamic_slice_in_dim(a, start, mm, axis=nb)  # noqa: E731
            old = jax.tree.map(cut, carry)
            new = chunk_fn(old, jax.tree.map(cut, extra), shared)
            fresh = start + lane >= p * mm
            new = jax.tree.map(lambda u, v: jnp.where(fresh.reshape((mm,) + (1,) * (u.ndim - nb - 1)), u, v), new, old)
            return jax.tree.map(lambda a, u: jax.lax.dynamic_update_slice_in_dim(a, u, start, axis=nb), carry, new)

        return jax.lax.fori_loop(0, n_pass, one_pass, carry)

    op = jax.custom_batching.custom_vmap(core)

    @op.def_vmap
    def _rule(axis_size, in_batched, carry, extra, shared, n_rfs):
        # One more leading batch axis on every operand (the core takes any number): no reshape, so
        # no copy of the carry at the boundary.
        args = jax.tree.map(lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape),
                            (carry, extra, shared, n_rfs), tuple(in_batched))
        out = op(*args)
        return out, jax.tree.map(lambda _: True, out)

    return op


def _update_slot(config: LWPRConfig, carry, extra, shared):
    """One slot's gated update for `_prefix_map`: (rf, yp) -> the updated rf and its yp if gated."""
    rf, _ = carry
    w, dw, ddw, gated = extra
    xn, yn = shared
    new, yp = _update_rf(config, rf, xn, yn, w, dw, ddw)
    keep = lambda u, v: jnp.where(gated, u, v)  # noqa: E731
    return jax.tree.map(keep, new, rf), jnp.where(gated, yp, 0.0)


def _update_gated(config: LWPRConfig, rfs: ReceptiveFields, xn, yn, w, dw, ddw, gated, n_rfs):
    """`_update_rf` of the active slots only (config.update_chunk = m > 0), m at a time: the same result
    as `_update_dense`, with the work of the active prefix (`_prefix_map`) instead of all K slots."""
    zeros = jnp.zeros(w.shape, w.dtype)
    rfs, yp_rf = _prefix_map(functools.partial(_update_slot, config), config.update_chunk,
                             (rfs, zeros), (w, dw, ddw, gated), (xn, yn), n_rfs)
    return rfs, yp_rf


def _set_slot(rfs: ReceptiveFields, slot, do, value: ReceptiveFields) -> ReceptiveFields:
    """rfs[slot] = value if do: a select over the K slots, which XLA fuses with the update's own select
    over them (a scatter into the scan's carry made XLA copy the carry's buffers instead)."""
    hit = (jnp.arange(rfs.c.shape[0]) == slot) & do
    return jax.tree.map(lambda a, v: jnp.where(hit.reshape(hit.shape + (1,) * (a.ndim - 1)), v[None], a),
                        rfs, value)


def _create(config: LWPRConfig, rfs: ReceptiveFields, n_rfs, do_create, xn, yn, i_max, w_max, w_gen,
            init_d, init_m, init_alpha) -> ReceptiveFields:
    """§3.9 creation in slot n_rfs if do_create, from the post-update best RF as template if trusted."""
    k = config.max_rfs
    best = jax.tree.map(lambda a: a[i_max], rfs)
    template = (w_max > 0.1 * w_gen) & best.trustworthy
    fresh = _fresh_rf(config, xn, yn,
                      jnp.where(template, best.D, init_d), jnp.where(template, best.M, init_m),
                      jnp.where(template, best.alpha, init_alpha),
                      jnp.where(template, best.beta0, yn),
                      jnp.where(template, best.nreg, config.init_nreg))
    return _set_slot(rfs, jnp.minimum(n_rfs, k - 1), do_create, fresh)


def _prune(config: LWPRConfig, rfs: ReceptiveFields, origin, n_rfs, prune, i_max, i_sec, xn, yn,
           init_d, init_m, init_alpha):
    """§3.9 pruning if prune: the victim's slot takes the last RF, the last slot is emptied; the slot
    map `origin` follows with the same two writes in the same order (victim == i_last ends empty)."""
    trace = jnp.trace(rfs.D, axis1=1, axis2=2)
    victim = jnp.where(trace[i_max] < trace[i_sec], i_max, i_sec)
    i_last = jnp.maximum(n_rfs - 1, 0)
    rfs = _set_slot(rfs, victim, prune, jax.tree.map(lambda a: a[i_last], rfs))
    empty = _fresh_rf(config, jnp.zeros_like(xn), jnp.zeros_like(yn), init_d, init_m, init_alpha,
                      jnp.zeros_like(yn), config.init_nreg)  # what init() puts in every slot
    rfs = _set_slot(rfs, i_last, prune, empty)
    origin = origin.at[victim].set(jnp.where(prune, i_last, origin[victim]))
    origin = origin.at[i_last].set(jnp.where(prune, -1, origin[i_last]))
    return rfs, origin


def _normalise(config: LWPRConfig, x, dtype):
    return jnp.asarray(x, dtype) / jnp.asarray(config.norm_in, dtype)


def update(config: LWPRConfig, state: LWPRState, x, y, hyper: Hyper | None = None):
    """Train on one sample (``lwpr_update``, §3): returns ``(state, y_fit, w_max)``.

    See ``update_with_origin`` for the arguments; this drops its slot map.
    """
    state, y_fit, w_max, _ = update_with_origin(config, state, x, y, hyper)
    return state, y_fit, w_max


def update_with_origin(config: LWPRConfig, state: LWPRState, x, y, hyper: Hyper | None = None):
    """``update`` that also says where every field went: ``(state, y_fit, w_max, origin)``.

    Creation fills slot ``n_rfs``; pruning moves the last field into the victim's slot. Per-slot
    quantities kept outside the model (a Purkinje weight per field) follow their field with
    ``origin``: slot j now holds the field that was in slot ``origin[j]`` before the update, or a new
    or empty one where ``origin[j] = -1``. Shape (K,), int32.

    Args:
      x: input, shape (N,). y: target, shape ().
      hyper: creation hyper-parameters as arrays (`Hyper`); None reads them from the config.
    Returns:
      state: the updated model (RF updates, then creation or pruning, §3.9).
      y_fit: the library's return value: activation-weighted mean of the *post-update* local
        models of the trustworthy RFs that were updated (0 if none), times norm_out (§3.8).
      w_max: the largest activation before the update (§3.1).
      origin: the slot map above.
    """
    rfs = state.rfs
    dtype = rfs.c.dtype
    k = config.max_rfs
    slots = jnp.arange(k)
    xn = _normalise(config, x, dtype)
    yn = jnp.asarray(y, dtype) / config.norm_out

    # §3.1 activations with the pre-update D; first index wins ties, as with the C's strict '>'.
    active = slots < state.n_rfs
    w, dw, ddw = _kernel(config, rfs, xn)
    w = jnp.where(active, w, 0.0)
    i_max = jnp.argmax(w)
    w_max = w[i_max]
    w_others = jnp.where(slots == i_max, -1.0, w)
    i_sec = jnp.argmax(w_others)
    w_sec = w_others[i_sec]

    # §3.2-3.7 the slots above the gate, in parallel; the others keep their state.
    gated = active & (w > _W_GATE)
    if config.update_chunk:
        rfs, yp_rf = _update_gated(config, rfs, xn, yn, w, dw, ddw, gated, state.n_rfs)
    else:
        rfs, yp_rf = _update_dense(config, rfs, xn, yn, w, dw, ddw, gated)
    rfs = rfs._replace(w=jnp.where(gated, w, 0.0))
    contributes = gated & rfs.trustworthy
    sum_w = jnp.sum(jnp.where(contributes, w, 0.0))
    y_fit = _safe_div(jnp.sum(jnp.where(contributes, w * yp_rf, 0.0)), sum_w)

    # §3.9 creation (w_max <= w_gen) at the end, from the post-update best RF as template if trusted.
    if hyper is None:
        w_gen, capacity = config.w_gen, k
        init_d, init_m, init_alpha = _init_matrices(config, dtype)
    else:
        w_gen, capacity = hyper.w_gen, jnp.minimum(hyper.capacity, k)
        init_d, init_m, init_alpha = hyper.init_D, hyper.init_M, hyper.init_alpha
    create = w_max <= w_gen
    full = state.n_rfs >= capacity
    do_create = create & ~full
    rfs = _create(config, rfs, state.n_rfs, do_create, xn, yn, i_max, w_max, w_gen, init_d, init_m, init_alpha)
    origin = jnp.where(slots < state.n_rfs, slots, -1)  # a created field's slot was empty before

    # §3.9 otherwise pruning (w_sec > w_prune): the RF with the smaller trace of D (the wider one,
    # the library's choice) goes, the last RF moves into its slot and the last slot is emptied. No
    # activation exceeds 1, so w_prune = 1 (the library's default) never prunes: nothing to compute.
    prune = ~create & (w_sec > config.w_prune)
    if config.w_prune < 1.0:
        rfs, origin = _prune(config, rfs, origin, state.n_rfs, prune, i_max, i_sec, xn, yn, init_d, init_m, init_alpha)

    state = LWPRState(
        rfs=rfs,
        n_rfs=state.n_rfs + do_create.astype(jnp.int32) - prune.astype(jnp.int32),
        n_overflow=state.n_overflow + (create & full).astype(jnp.int32),
        n_pruned=state.n_pruned + prune.astype(jnp.int32),
        n_updates=state.n_updates + 1)
    return state, y_fit * config.norm_out, w_max, origin


def _predict_parts(config: LWPRConfig, state: LWPRState, x, cutoff):
    """Per-slot activation, local prediction and variance terms at x (§4)."""
    rfs = state.rfs
    dtype = rfs.c.dtype
    n = config.n_in
    xn = _normalise(config, x, dtype)
    active = jnp.arange(config.max_rfs) < state.n_rfs
    w, _, _ = _kernel(config, rfs, xn)
    w = jnp.where(active, w, 0.0)
    idx = jnp.arange(n)
    use_last = jnp.sum(jnp.where(idx == rfs.nreg[:, None] - 1, rfs.n_data, 0.0), axis=1) > 2 * n
    n_used = rfs.nreg - jnp.where(use_last, 0, 1)  # R' directions enter the prediction
    used = idx < n_used[:, None]
    s, _ = jax.vmap(_projections)(rfs.U, rfs.P, xn - rfs.mean_x, used)
    yp_rf = rfs.beta0 + jnp.sum(rfs.beta * s, axis=1)
    r_used = idx == jnp.maximum(n_used, 1)[:, None] - 1
    contributes = active & rfs.trustworthy & (w > cutoff)
    return w, yp_rf, s, used, r_used, contributes


def _predict(config: LWPRConfig, state: LWPRState, x, cutoff):
    """(y, every active slot's activation, the activations of the slots that entered y)."""
    w, yp_rf, _, _, _, contributes = _predict_parts(config, state, x, cutoff)
    wc = jnp.where(contributes, w, 0.0)
    y = _safe_div(jnp.sum(wc * yp_rf), jnp.sum(wc))
    return y * config.norm_out, w, wc


def predict(config: LWPRConfig, state: LWPRState, x, cutoff=0.0):
    """Prediction ``(y, activations)`` at one input x, shape (N,) (``lwpr_predict``, §4).

    y is the activation-weighted mean of the local linear models of the trustworthy RFs whose
    activation exceeds ``cutoff`` (Eq. 7; 0 if there is none), times norm_out. ``activations`` are the
    Gaussian (or BiSquare) weights p_k(x) of Eq. 5 of all K slots, 0 in inactive slots, whatever the
    cutoff and trust: what a Purkinje layer (u = Σ r_k p_k) needs. Shape (K,).
    """
    y, w, _ = _predict(config, state, x, cutoff)
    return y, w


def predict_weights(config: LWPRConfig, state: LWPRState, x, cutoff=0.0):
    """Prediction ``(y, weights)`` as the DTU group's modified library returns it (LWPR.zip,
    ``python/lwprmodule.c:PyLWPR_predict`` L622-643 over ``src/lwpr_aux.c:lwpr_aux_predict_one_T``
    L1159-1187): y as in `predict`, and per slot the activation of the RFs that entered y (trustworthy,
    activation above ``cutoff``), 0 elsewhere. Shape (K,). What that group's Purkinje layer multiplies by
    its weights (``LWPRandC_class.py`` L71-86), where `predict`'s activations keep every active RF.
    """
    y, _, wc = _predict(config, state, x, cutoff)
    return y, wc


def predict_conf(config: LWPRConfig, state: LWPRState, x, cutoff=0.0):
    """Prediction with a confidence bound ``(y, conf)`` (``lwpr_predict_conf``, §4).

    conf is 1e20 (times norm_out) where no RF contributes, as in the library.
    """
    w, yp_rf, s, used, r_used, contributes = _predict_parts(config, state, x, cutoff)
    rfs = state.rfs
    wc = jnp.where(contributes, w, 0.0)
    sum_w = jnp.sum(wc)
    y = _safe_div(jnp.sum(wc * yp_rf), sum_w)
    leverage = jnp.sum(jnp.where(used, s * s / rfs.SSs2, 0.0), axis=1)
    sigma2 = (_safe_div(_pick(rfs.sum_e_cv2, r_used), _pick(rfs.sum_w, r_used) - rfs.SSp)
              * (1.0 + w * leverage))
    spread = jnp.sum(wc * sigma2) + jnp.sum(wc * yp_rf * yp_rf) - jnp.sum(wc * yp_rf) * y
    conf = jnp.where(sum_w > 0.0, jnp.sqrt(jnp.abs(spread)) / jnp.where(sum_w > 0.0, sum_w, 1.0),
                     1e20)
    return y * config.norm_out, conf * config.norm_out


class ReplayResult(NamedTuple):
    """What ``replay`` returns (T updates, C checkpoints, Q test inputs)."""

    y_pred: jax.Array  # shape=(T,): update's return value after each update
    w_max: jax.Array  # shape=(T,)
    num_rfs: jax.Array  # shape=(T,), int32: field count after each update
    test_pred: jax.Array  # shape=(C, Q): predictions on X_test after the checkpoint updates
    test_conf: jax.Array  # shape=(C, Q): confidence bounds on X_test at the checkpoints
    checkpoint_states: LWPRState  # every leaf with a leading axis C: the model at the checkpoints
    state: LWPRState  # the final model


def _replay(config: LWPRConfig, n_ck: int, state, X, Y, X_test, ck_index, cutoff):
    dtype = state.rfs.c.dtype
    preds = jnp.zeros((2, n_ck, X_test.shape[0]), dtype)
    states = jax.tree.map(lambda a: jnp.zeros((n_ck,) + a.shape, a.dtype), state)

    def record(state, preds, states, i):
        y, conf = jax.vmap(lambda x: predict_conf(config, state, x, cutoff))(X_test)
        states = jax.tree.map(lambda buf, a: buf.at[i].set(a), states, state)
        return preds.at[0, i].set(y).at[1, i].set(conf), states

    def step(carry, inp):
        state, preds, states = carry
        x, y, i = inp
        state, y_fit, w_max = update(config, state, x, y)
        if n_ck:
            preds, states = jax.lax.cond(i >= 0, record, lambda s, p, b, i: (p, b),
                                         state, preds, states, i)
        return (state, preds, states), (y_fit, w_max, state.n_rfs)

    (state, preds, states), (y_fit, w_max, num_rfs) = jax.lax.scan(
        step, (state, preds, states), (X, Y, ck_index))
    return ReplayResult(y_fit, w_max, num_rfs, preds[0], preds[1], states, state)


_replay_jit = jax.jit(_replay, static_argnames=("config", "n_ck"))


def replay(config: LWPRConfig, X, Y, X_test=None, checkpoints: Sequence[int] = (),
           dtype=None, state: LWPRState | None = None, cutoff=0.0) -> ReplayResult:
    """Fit LWPR offline to a logged stream, in order, with one ``lax.scan`` (jitted here).

    Args:
      X: inputs, shape (T, N); Y: targets, shape (T,).
      X_test: optional test inputs, shape (Q, N), predicted (with confidence) at each checkpoint.
      checkpoints: strictly ascending 1-based update counts in 1..T (as in the reference data) after
        which the model is recorded and X_test predicted.
      dtype: None for JAX's default float (float64 under ``jax.enable_x64``, else float32, what
        runs inside MJX); float64 needs x64 enabled. Ignored when ``state`` is given.
      state: start from this model instead of an empty one.
      cutoff: activation cutoff of the test predictions (the library's Python default, 0).
    The compiled function is cached per (config, shapes, dtype): new data or checkpoint values with the
    same number of checkpoints do not recompile.
    """
    if state is not None:
        dtype = state.rfs.c.dtype
    dtype = _check_dtype(jnp.asarray(0.0).dtype if dtype is None else dtype)
    X = jnp.asarray(X, dtype)
    Y = jnp.asarray(Y, dtype)
    if X.ndim != 2 or X.shape[1] != config.n_in or Y.shape != X.shape[:1]:
        raise ValueError(f"replay: X must be (T, {config.n_in}) and Y (T,), got {X.shape}, {Y.shape}")
    ck = np.asarray(checkpoints, dtype=np.int64).reshape(-1)
    if ck.size and (np.any(np.diff(ck) <= 0) or ck[0] < 1 or ck[-1] > X.shape[0]):
        raise ValueError(f"replay: checkpoints must ascend strictly within 1..{X.shape[0]}, "
                         f"got {ck.tolist()}")
    ck_index = np.full(X.shape[0], -1, np.int32)
    ck_index[ck - 1] = np.arange(ck.size, dtype=np.int32)
    X_test = jnp.zeros((0, config.n_in), dtype) if X_test is None else jnp.asarray(X_test, dtype)
    if X_test.ndim != 2 or X_test.shape[1] != config.n_in:
        raise ValueError(f"replay: X_test must be (Q, {config.n_in}), got {X_test.shape}")
    if state is None:
        state = init(config, dtype)
    return _replay_jit(config, int(ck.size), state, X, Y, X_test, jnp.asarray(ck_index),
                       jnp.asarray(cutoff, dtype))
