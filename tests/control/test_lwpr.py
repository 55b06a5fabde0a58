"""Tests of mjx_fable.control.lwpr against the reference LWPR C library (1.2.6) and docs/lwpr_algorithm.md.

Reference data (tests/control/data/lwpr; docs/lwpr.md, "Reference data"): the library's outputs on the 2-D
"cross" benchmark for five settings: per-update return values, field counts, full state snapshots,
test-grid predictions and confidence bounds. Three (distance-metric learning on) are copied from
shared/lwpr/reference; the two `noD*` settings (update_D off, as the paper's authors ran LWPR) were
made with scripts/lwpr_reference from the authors' modified library, whose update is the published
one's and whose `predict` also returns the fields' weights (`test_weights_*`).
"""

import mjx_fable  # noqa: F401  (first: sets the jaxlib 0.10.2 XLA:CPU workaround before jax computes)

import dataclasses  # noqa: E402
import functools  # noqa: E402
import math  # noqa: E402
import pathlib  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from mjx_fable.control import lwpr  # noqa: E402

DATA = pathlib.Path(__file__).parent / "data" / "lwpr"
K_CROSS = 64  # capacity for the cross runs: the library needs at most 47 fields there

# The reference settings (docs/lwpr.md "Reference data"); everything else at library defaults.
SETTINGS = {
    "default": {},
    "lib_example": dict(init_D=50.0, init_alpha=250.0, w_gen=0.2),
    "fullD_meta": dict(init_D=25.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=True),
    # distance-metric learning off: library defaults, and the cerebellum's setting on the 2-D data
    "noD": dict(update_D=False),
    "noD_cerebellum": dict(init_D=0.7, init_alpha=500.0, w_gen=0.6, add_threshold=0.95,
                           update_D=False, diag_only=True, meta=False),
}

# Tolerances for float64 parity. The library itself moves its per-update predictions by up to 6e-10
# under a relative input perturbation of 1e-12 (README "How close a port should be"); XLA sums in a
# different order than the C code (rounding differences at the 1e-16 level), which the stream amplifies
# to ~1e-12 (measured max 1.3e-12). 1e-9 leaves that margin and still catches any algorithmic slip,
# which shows up at >= 1e-6 within a few updates.
PRED_ATOL = 1e-9
# State fields span 1e-20 (var_x after a field's first update) to 1e5 (n_data): relative 1e-8, plus an
# absolute floor of 1e-12 times the field's largest magnitude over the whole run, for entries born of
# cancellation (x - mean_x of a field's first updates is 1e-10 of x, so its last bits are rounding).
# Measured worst case: 1.1e-9 of |ref| + 1e-6.
STATE_RTOL = 1e-8
STATE_ATOL_REL = 1e-12
# Field name in the snapshots where it differs from ours.
SNAP_NAME = {"nreg": "nReg", "lam": "lambda"}
# Per-direction fields: (K, R, N) matrices here are (K, N, R) there; (K, R) vectors. Directions beyond
# a field's nReg are zero in the snapshots and pristine "new direction" values here (docs/lwpr_algorithm.md §5.1).
DIRECTION_MATRICES = ("U", "P", "SXresYres", "SSXres")
DIRECTION_VECTORS = ("beta", "SSs2", "SSYres", "H", "r", "sum_w", "sum_e_cv2", "n_data", "lam", "s")


def load(name):
    with np.load(DATA / f"{name}.npz") as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="session")
def cross():
    return load("cross")


def snapshot_steps(snap):
    return sorted({int(k.split("_")[0][len("step"):]) for k in snap})


def replay_reference(cross, setting, dtype, checkpoints, max_rfs=K_CROSS):
    config = lwpr.LWPRConfig(n_in=2, max_rfs=max_rfs, **SETTINGS[setting])
    res = lwpr.replay(config, cross["X_stream"], cross["Y_stream"], cross["X_test"], checkpoints,
                      dtype=dtype)
    return jax.tree.map(np.asarray, res)


@pytest.fixture(scope="session")
def reference_runs(cross):
    """Per setting: (trace, snapshot, checkpoints, float64 replay, float32 replay)."""
    runs = {}
    for setting in SETTINGS:
        trace, snap = load(f"trace_cross_{setting}"), load(f"snap_cross_{setting}")
        checkpoints = sorted(set(trace["checkpoint_n"].tolist()) | set(snapshot_steps(snap)))
        with jax.enable_x64(True):
            r64 = replay_reference(cross, setting, jnp.float64, checkpoints)
        r32 = replay_reference(cross, setting, jnp.float32, checkpoints)
        runs[setting] = (trace, snap, checkpoints, r64, r32)
    return runs


def nmse(pred, y):
    return np.mean((np.asarray(pred, np.float64) - y) ** 2, axis=-1) / np.var(y)


# ---------------------------------------------------------------------------------------------------
# float64 parity with the library


@pytest.mark.parametrize("setting", list(SETTINGS))
def test_float64_trace_matches_library(reference_runs, setting):
    """Field count equal after every update; update returns, w_max, test predictions within 1e-9."""
    trace, _, checkpoints, r64, _ = reference_runs[setting]
    assert r64.y_pred.dtype == np.float64
    np.testing.assert_array_equal(r64.num_rfs, trace["num_rfs"])
    np.testing.assert_allclose(r64.y_pred, trace["yp_update"], rtol=0, atol=PRED_ATOL)
    np.testing.assert_allclose(r64.w_max, trace["w_max"], rtol=0, atol=PRED_ATOL)
    rows = [checkpoints.index(n) for n in trace["checkpoint_n"]]
    np.testing.assert_allclose(r64.test_pred[rows], trace["test_pred"], rtol=0, atol=PRED_ATOL)
    np.testing.assert_allclose(r64.test_conf[-1], trace["test_conf_final"], rtol=0, atol=PRED_ATOL)
    assert r64.state.n_overflow == 0 and r64.state.n_pruned == 0


@pytest.mark.parametrize("setting", list(SETTINGS))
def test_float64_state_snapshots_match_library(reference_runs, setting):
    """Every field of every active RF at every snapshot step (1 .. 10000) equals the library's."""
    _, snap, checkpoints, r64, _ = reference_runs[setting]
    fields = lwpr.ReceptiveFields._fields
    scale = {f: max(float(np.max(np.abs(snap[f"step{step}_{SNAP_NAME.get(f, f)}"]), initial=0.0))
                    for step in snapshot_steps(snap)) for f in fields}
    for step in snapshot_steps(snap):
        row = checkpoints.index(step)
        n = int(r64.checkpoint_states.n_rfs[row])
        nreg = r64.checkpoint_states.rfs.nreg[row, :n]
        assert n == snap[f"step{step}_nReg"].shape[0], step
        for field in fields:
            ours = getattr(r64.checkpoint_states.rfs, field)[row, :n]
            ref = snap[f"step{step}_{SNAP_NAME.get(field, field)}"]
            if field in DIRECTION_MATRICES:
                ours = np.swapaxes(ours, 1, 2)
                live = (np.arange(ref.shape[2])[None, :] < nreg[:, None])[:, None, :]
                ours = np.where(live, ours, ref)
            elif field in DIRECTION_VECTORS:
                ours = np.where(np.arange(ref.shape[1])[None, :] < nreg[:, None], ours, ref)
            np.testing.assert_allclose(
                ours.astype(np.float64), ref, rtol=STATE_RTOL, atol=STATE_ATOL_REL * scale[field],
                err_msg=f"{setting} step {step} field {field}")


# ---------------------------------------------------------------------------------------------------
# float32 (what runs inside MJX)

# float32 vs float64 test nMSE on the cross grid, measured (relative): after 10,000 updates -0.47 %,
# -0.34 %, +1.68 %, -0.001 %, +0.004 % (default, lib_example, fullD_meta, noD, noD_cerebellum); worst
# over the checkpoints from 100 updates on 0.47 %, 1.0 %, 4.8 %, 0.008 %, 0.02 % (without distance-
# metric learning float32 keeps the field count equal at every update). The first checkpoints (25, 50
# updates) are left out: there the library itself extrapolates wildly (float64 nMSE 157 after 25
# updates for lib_example) and float32 exp underflow zeroes some far-field weights.
F32_NMSE_REL = 0.10
F32_FINAL_NMSE_REL = 0.03


@pytest.mark.parametrize("setting", list(SETTINGS))
def test_float32_accuracy_close_to_float64(reference_runs, cross, setting):
    trace, _, checkpoints, r64, r32 = reference_runs[setting]
    assert r32.y_pred.dtype == np.float32
    for leaf in jax.tree.leaves(r32):
        if leaf.dtype.kind == "f":
            assert np.all(np.isfinite(leaf))
    rows = [checkpoints.index(n) for n in trace["checkpoint_n"] if n >= 100]
    e32 = nmse(r32.test_pred[rows], cross["Y_test"])
    e64 = nmse(r64.test_pred[rows], cross["Y_test"])
    np.testing.assert_allclose(e32, e64, rtol=F32_NMSE_REL)
    np.testing.assert_allclose(e32[-1], e64[-1], rtol=F32_FINAL_NMSE_REL)
    # Field counts may drift in float32 (docs/lwpr_algorithm.md §5.3 item 4); measured: never by more than 1.
    assert np.max(np.abs(r32.num_rfs - trace["num_rfs"])) <= 2


# ---------------------------------------------------------------------------------------------------
# predict_weights: the modified library's (y, weights)


@pytest.mark.parametrize("setting", ["noD", "noD_cerebellum"])
def test_predict_weights_match_modified_library(reference_runs, cross, setting):
    """(y, weights) on the 1681-point grid equal the modified library's lwpr_predict with a weights
    buffer (what its Python predict returns): a field's activation where it entered y (trustworthy,
    w > cutoff), else exactly 0, and 0 in the empty slots. After the last update every field is
    trusted; after update 10 of noD_cerebellum 2 of its 4 fields are not, so their weights are 0."""
    trace, _, checkpoints, r64, _ = reference_runs[setting]
    config = lwpr.LWPRConfig(n_in=2, max_rfs=K_CROSS, **SETTINGS[setting])
    cases = [("final", r64.state, trace["test_weights_final"], trace["test_pred"][-1])]
    if "test_weights_at" in trace:
        row = checkpoints.index(int(trace["weights_at_n"][0]))
        # The library's y is recorded only at the trace checkpoints: here y is checked against our
        # predict_conf at that step (itself checked against the library at the checkpoints).
        cases.append((f"after update {checkpoints[row]}",
                      jax.tree.map(lambda a: a[row], r64.checkpoint_states), trace["test_weights_at"],
                      r64.test_pred[row]))
    with jax.enable_x64(True):
        X = jnp.asarray(cross["X_test"], jnp.float64)
        grid = jax.jit(jax.vmap(lambda s, x, c: lwpr.predict_weights(config, s, x, c),
                                in_axes=(None, 0, None)))
        for name, state, ref_w, ref_y in cases:
            state = jax.tree.map(jnp.asarray, state)
            n = int(state.n_rfs)
            assert n == ref_w.shape[1], name
            y, w = (np.asarray(a) for a in grid(state, X, 0.0))
            assert w.dtype == np.float64 and w.shape == (X.shape[0], K_CROSS)
            np.testing.assert_array_equal(w[:, :n] == 0.0, ref_w == 0.0, err_msg=name)
            np.testing.assert_allclose(w[:, :n], ref_w, rtol=0, atol=PRED_ATOL, err_msg=name)
            np.testing.assert_array_equal(w[:, n:], 0.0, err_msg=name)
            np.testing.assert_allclose(y, ref_y, rtol=0, atol=PRED_ATOL, err_msg=name)
            # A cutoff keeps only the fields above it (the library's strict w > cutoff).
            _, w_cut = (np.asarray(a) for a in grid(state, X, 0.001))
            np.testing.assert_array_equal(w_cut[:, :n] == 0.0, ref_w <= 0.001, err_msg=name)
            np.testing.assert_allclose(w_cut[:, :n], np.where(ref_w > 0.001, ref_w, 0.0), rtol=0,
                                       atol=PRED_ATOL, err_msg=name)
    # Not vacuous: noD's narrow fields fall below the cutoff on much of the grid (noD_cerebellum's
    # wide ones never do), and an untrusted field has weight 0 everywhere.
    if setting == "noD":
        assert np.mean(trace["test_weights_final"] <= 0.001) > 0.5
    if "test_weights_at" in trace:
        assert np.any(np.all(trace["test_weights_at"] == 0.0, axis=0))


def adversarial_streams(rng, n_steps, n_in):
    x0 = rng.uniform(-1.0, 1.0, n_in)
    X = rng.uniform(-1.0, 1.0, (n_steps, n_in))
    y = np.sin(3.0 * X[:, 0]) * np.cos(2.0 * X[:, 1]) + 0.1 * rng.normal(size=n_steps)
    return {
        "constant input and target": (np.tile(x0, (n_steps, 1)), np.full(n_steps, 0.3)),
        "constant input, noisy target": (np.tile(x0, (n_steps, 1)), rng.normal(size=n_steps)),
        "two samples repeated": (np.tile(X[:2], (n_steps // 2, 1)), np.tile(y[:2], n_steps // 2)),
        "huge targets (1e6)": (X, 1e6 * y),
        "tiny targets (1e-6)": (X, 1e-6 * y),
        "inputs jump to 1e3 times the range": (
            np.concatenate([X[: n_steps // 2], 1e3 * X[n_steps // 2:]]), y),
    }


def test_float32_no_nan_on_adversarial_input():
    """Degenerate streams keep every state leaf and output finite in float32 (cerebellum config)."""
    config = lwpr.LWPRConfig(n_in=5, max_rfs=32, init_D=0.7, init_alpha=500.0, w_gen=0.6,
                             add_threshold=0.95, diag_only=False, meta=True)
    rng = np.random.default_rng(1)
    n_steps = 4000
    X_test = np.concatenate([rng.uniform(-1, 1, (20, 5)), 1e3 * rng.uniform(-1, 1, (20, 5))])
    for name, (X, Y) in adversarial_streams(rng, n_steps, 5).items():
        res = lwpr.replay(config, X, Y, X_test, [n_steps // 2, n_steps], dtype=jnp.float32)
        for path, leaf in jax.tree_util.tree_flatten_with_path(res)[0]:
            if leaf.dtype.kind == "f":
                assert np.all(np.isfinite(np.asarray(leaf))), (name, jax.tree_util.keystr(path))
        assert int(res.state.n_rfs) >= 1, name
        # Far outside every field: no field contributes, so the library's 0 and conf 1e20.
        far_y, far_conf = np.asarray(res.test_pred[-1, 20:]), np.asarray(res.test_conf[-1, 20:])
        assert np.all(far_y == 0.0) and np.allclose(far_conf, 1e20), name


def test_batched_predict_matches_single_predictions(reference_runs, cross):
    """jit(vmap(predict)) over the 1681-point grid equals predictions one at a time (float32)."""
    state = jax.tree.map(jnp.asarray, reference_runs["default"][4].state)
    config = lwpr.LWPRConfig(n_in=2, max_rfs=K_CROSS)
    X = jnp.asarray(cross["X_test"], jnp.float32)
    batched = jax.jit(jax.vmap(lambda x: lwpr.predict(config, state, x)[0]))(X)
    single = jax.jit(lambda x: lwpr.predict(config, state, x)[0])
    rows = np.arange(0, X.shape[0], 40)
    expected = np.array([single(X[i]) for i in rows])
    np.testing.assert_allclose(np.asarray(batched)[rows], expected, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------------------------------
# Pruning (§3.9): two overlapping fields above w_prune, the wider one goes, the last moves into its slot


@functools.lru_cache(maxsize=None)
def _jitted_update(config):
    """One compiled update per config, shared by the tests (x, y as Python floats, n_in = 1)."""
    return jax.jit(lambda s, x, y: lwpr.update(config, s, jnp.array([x]), jnp.asarray(y)))


def _prune_scene(w_prune):
    """Fields A (c=0), B (c=0.45), C (c=3) from three creating samples, then B made narrower."""
    config = lwpr.LWPRConfig(n_in=1, max_rfs=4, w_prune=w_prune)
    step = _jitted_update(config)
    state = lwpr.init(config, jnp.float64)
    for x, y in ((0.0, 0.1), (0.45, 0.2), (3.0, 0.3)):  # each has w_max <= w_gen = 0.1: a creation
        state = step(state, x, y)[0]
    assert int(state.n_rfs) == 3
    rfs = state.rfs
    narrow = 50.0  # trace 50 > A's 25: B is the narrower field
    rfs = rfs._replace(D=rfs.D.at[1].set([[narrow]]), M=rfs.M.at[1].set([[math.sqrt(narrow)]]))
    return config, step, state._replace(rfs=rfs)


@pytest.mark.parametrize("x, max_is_wider", [(0.25, True), (0.30, False)])
def test_pruning_removes_wider_field_and_moves_last_into_gap(x, max_is_wider):
    with jax.enable_x64(True):
        config, step, state = _prune_scene(w_prune=0.3)
        w_a, w_b = math.exp(-12.5 * x ** 2), math.exp(-25.0 * (x - 0.45) ** 2)
        assert min(w_a, w_b) > 0.3 and (w_a > w_b) == max_is_wider  # both above w_prune
        pruned, y_fit, w_max = step(state, x, 0.5)
        # The same sample with pruning disabled (the library default w_prune = 1): no pruning.
        _, step_np, state_np = _prune_scene(w_prune=1.0)
        kept, y_fit_np, _ = step_np(state_np, x, 0.5)
        assert int(kept.n_rfs) == 3 and int(kept.n_pruned) == 0
        # A (slot 0, trace 25) is the wider one and goes, whether it had the largest or the second
        # largest activation; C, the last field, moves into slot 0; B keeps slot 1; slot 2 is emptied.
        assert int(pruned.n_rfs) == 2 and int(pruned.n_pruned) == 1 and int(pruned.n_overflow) == 0
        assert float(w_max) == pytest.approx(max(w_a, w_b), rel=1e-12)
        assert float(y_fit) == pytest.approx(float(y_fit_np), rel=1e-12)  # computed before pruning
        moved_c = jax.tree.map(lambda a: a[2], kept.rfs)
        updated_b = jax.tree.map(lambda a: a[1], kept.rfs)
        pristine = jax.tree.map(lambda a: a[3], lwpr.init(config, jnp.float64).rfs)
        for slot, want in ((0, moved_c), (1, updated_b), (2, pristine)):
            for field, a, b in zip(lwpr.ReceptiveFields._fields, pruned.rfs, want):
                np.testing.assert_allclose(np.asarray(a[slot]), np.asarray(b), rtol=1e-12, atol=0,
                                           err_msg=f"slot {slot} {field}")
        assert float(pruned.rfs.c[0, 0]) == 3.0 and float(pruned.rfs.c[1, 0]) == 0.45


# ---------------------------------------------------------------------------------------------------
# Meta learning (§3.5 step 5) and the plain learning-rate rule


def test_meta_learning_diag(cross):
    """diag_only + meta: b moves by at most 0.1 per update and stays in [-10, 10], alpha = exp(b)
    (or exp(b)/2 after a step-size guard), off-diagonal rates untouched, D = diag(M²)."""
    n_last, window = 3000, 6
    checkpoints = list(range(n_last - window + 1, n_last + 1))
    init_alpha = 250.0
    config = lwpr.LWPRConfig(n_in=2, max_rfs=K_CROSS, init_alpha=init_alpha, w_gen=0.2, meta=True)
    with jax.enable_x64(True):
        res = lwpr.replay(config, cross["X_stream"][:n_last], cross["Y_stream"][:n_last],
                          checkpoints=checkpoints, dtype=jnp.float64)
    rfs = jax.tree.map(np.asarray, res.checkpoint_states.rfs)
    n = np.asarray(res.checkpoint_states.n_rfs)
    diag = np.eye(2, dtype=bool)
    b0 = math.log(init_alpha + 1e-10)
    for t in range(window):
        live = slice(0, n[t])
        b, alpha, h = rfs.b[t, live], rfs.alpha[t, live], rfs.h[t, live]
        b_d, a_d = b[:, diag], alpha[:, diag]
        assert np.all(np.abs(b_d) <= 10.0)
        # atol: a field made from a template has b = log(alpha + 1e-10).
        halved = np.isclose(a_d, 0.5 * np.exp(b_d), rtol=1e-12, atol=2e-10)
        assert np.all(np.isclose(a_d, np.exp(b_d), rtol=1e-12, atol=2e-10) | halved)
        off = ~diag
        np.testing.assert_array_equal(alpha[:, off], init_alpha)
        np.testing.assert_allclose(b[:, 0, 1], b0, rtol=1e-14)  # b lives on the upper triangle
        np.testing.assert_array_equal(b[:, 1, 0], 0.0)
        np.testing.assert_array_equal(h[:, off], 0.0)
        np.testing.assert_allclose(rfs.D[t, live][:, diag], rfs.M[t, live][:, diag] ** 2, rtol=1e-15)
        if t:
            both = slice(0, n[t - 1])
            assert np.all(np.abs(rfs.b[t, both][:, diag] - rfs.b[t - 1, both][:, diag]) <= 0.1 + 1e-12)
    moved = np.abs(rfs.b[-1, : n[-1]][:, diag] - b0)
    assert np.max(moved) > 0.5  # meta learning did act, so the checks above are not vacuous
    assert np.any(rfs.h[-1, : n[-1]][:, diag] != 0.0)


def test_step_guard_halves_rate_and_skips_the_step(cross):
    """No meta: a step alpha·T·G > 0.1·max|M| halves that rate and leaves that M element as it is
    (§3.5 step 6), so rates are init_alpha / 2^k; h never moves. A large init_alpha (1e4) makes the
    guard fire (it never does in the reference runs)."""
    n_steps, init_alpha = 2000, 1e4
    config = lwpr.LWPRConfig(n_in=2, max_rfs=K_CROSS, init_alpha=init_alpha)
    with jax.enable_x64(True):
        res = lwpr.replay(config, cross["X_stream"][:n_steps], cross["Y_stream"][:n_steps],
                          checkpoints=np.arange(1, n_steps + 1), dtype=jnp.float64)
    diag = (slice(None), slice(None), [0, 1], [0, 1])
    alpha = np.asarray(res.checkpoint_states.rfs.alpha)[diag]  # (T, K, N)
    m = np.asarray(res.checkpoint_states.rfs.M)[diag]
    existed = (np.arange(K_CROSS)[None, :] < np.asarray(res.checkpoint_states.n_rfs)[:-1, None])
    changed = (alpha[1:] != alpha[:-1]) & existed[..., None]
    halved = changed & np.isclose(alpha[1:], 0.5 * alpha[:-1], rtol=1e-15)
    assert np.array_equal(changed, halved) and halved.sum() > 0  # rates change only by halving
    np.testing.assert_array_equal(m[1:][halved], m[:-1][halved])  # ... and then skip the step
    k = np.log2(init_alpha / alpha[-1][existed[-1]])
    np.testing.assert_allclose(k, np.round(k), atol=1e-12)
    np.testing.assert_array_equal(np.asarray(res.state.rfs.h), 0.0)
    assert np.all(np.isfinite(np.asarray(res.y_pred)))


# ---------------------------------------------------------------------------------------------------
# Adding PLS directions (§3.6, §3.7): never seen on the 2-D cross data, where nReg starts at N = 2


def test_projection_added_as_the_library_initialises_it():
    rng = np.random.default_rng(0)
    n_steps = 1500
    X = rng.uniform(-1.0, 1.0, (n_steps, 3))
    Y = X @ np.array([1.0, -2.0, 3.0]) + 0.05 * rng.normal(size=n_steps)
    config = lwpr.LWPRConfig(n_in=3, max_rfs=8, init_D=1.0)
    with jax.enable_x64(True):
        res = lwpr.replay(config, X, Y, checkpoints=np.arange(1, n_steps + 1), dtype=jnp.float64)
    rfs = jax.tree.map(np.asarray, res.checkpoint_states.rfs)
    n_rfs = np.asarray(res.checkpoint_states.n_rfs)
    tau, final, init = config.tau_lambda, config.final_lambda, config.init_lambda
    adds = 0
    for t in range(1, n_steps):
        for k in range(n_rfs[t - 1]):  # fields that existed before update t
            r_old, r_new = rfs.nreg[t - 1, k], rfs.nreg[t, k]
            assert r_new - r_old in (0, 1) and r_new <= 3
            if r_new > r_old:
                adds += 1
                r = r_new - 1
                assert rfs.SSp[t, k] == 0.0
                assert rfs.n_data[t, k, r] == 1.0  # starts at 0, counted once: 0·λ + 1
                assert rfs.lam[t, k, r] == pytest.approx(tau * init + final * (1 - tau), rel=1e-15)
    assert adds >= 1


# ---------------------------------------------------------------------------------------------------
# Capacity


def test_capacity_saturates_and_counts_overflow(cross):
    """K = 8 < the 23 fields the library makes: count stops at 8, dropped creations are counted,
    and until the 9th creation everything equals the library."""
    k = 8
    trace = load("trace_cross_default")
    with jax.enable_x64(True):
        res = jax.tree.map(np.asarray, replay_reference(cross, "default", jnp.float64, (), max_rfs=k))
    num = res.num_rfs
    assert num.max() == k and num[-1] == k and np.all(np.diff(num) >= 0)
    before = np.concatenate([[0], num[:-1]])
    creation_due = res.w_max <= 0.1  # w_gen
    assert int(res.state.n_overflow) == int(np.sum(creation_due & (before == k)))
    assert int(res.state.n_overflow) > 0
    first_drop = int(np.argmax(trace["num_rfs"] > k))
    np.testing.assert_array_equal(num[:first_drop], trace["num_rfs"][:first_drop])
    np.testing.assert_allclose(res.y_pred[:first_drop], trace["yp_update"][:first_drop],
                               rtol=0, atol=PRED_ATOL)
    assert np.all(np.isfinite(res.y_pred))


# ---------------------------------------------------------------------------------------------------
# jit / vmap / scan / eager agree; no recompilation


def test_jit_vmap_eager_agree_and_no_recompile():
    config = lwpr.LWPRConfig(n_in=5, max_rfs=8, init_D=0.7, init_alpha=500.0, w_gen=0.6,
                             add_threshold=0.95)
    legs, batch, n_steps = 4, 3, 8
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (n_steps, batch, legs, 5)).astype(np.float32)
    Y = np.sin(X.sum(-1)).astype(np.float32)

    def rollout(state, X, Y):
        """Every model updated every step: scan over time, vmap over batch and legs."""
        per_model = lambda s, x, y: lwpr.update(config, s, x, y)
        step = jax.vmap(jax.vmap(per_model))

        def body(state, xy):
            state, y_fit, w_max = step(state, *xy)
            y_pred, act = jax.vmap(jax.vmap(lambda s, x: lwpr.predict(config, s, x)))(state, xy[0])
            return state, (y_fit, w_max, y_pred, act)

        return jax.lax.scan(body, state, (X, Y))

    rollout_jit = jax.jit(rollout)
    empty = lwpr.init(config, jnp.float32)
    states = jax.tree.map(lambda a: jnp.broadcast_to(a, (batch, legs) + a.shape), empty)
    final, (y_fit, w_max, y_pred, act) = rollout_jit(states, X, Y)
    assert rollout_jit._cache_size() == 1
    rollout_jit(states, X + 0.1, Y)  # new data, same shapes: no retrace
    assert rollout_jit._cache_size() == 1

    # One model (batch 1, leg 2) stepped eagerly, op by op, without any jit.
    b, leg = 1, 2
    state = empty
    for t in range(n_steps):
        state, yf, wm = lwpr.update(config, state, jnp.asarray(X[t, b, leg]), jnp.asarray(Y[t, b, leg]))
        yp, a = lwpr.predict(config, state, jnp.asarray(X[t, b, leg]))
        np.testing.assert_allclose(yf, y_fit[t, b, leg], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(wm, w_max[t, b, leg], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(yp, y_pred[t, b, leg], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a, act[t, b, leg], rtol=1e-5, atol=1e-6)
    mine = jax.tree.map(lambda a: a[b, leg], final)
    assert int(mine.n_rfs) == int(state.n_rfs) >= 2
    for got, want in zip(jax.tree.leaves(mine), jax.tree.leaves(state)):
        np.testing.assert_allclose(np.asarray(got, np.float64), np.asarray(want, np.float64),
                                   rtol=1e-4, atol=1e-5)
    # Inactive slots have zero activation.
    n_final = np.asarray(final.n_rfs)
    assert np.all(np.asarray(act[-1])[np.arange(8)[None, None, :] >= n_final[..., None]] == 0.0)
    # Models are independent: a different batch member saw different data.
    assert not np.allclose(np.asarray(final.rfs.c[0, 0]), np.asarray(final.rfs.c[1, 0]))


def test_replay_does_not_recompile_on_new_data(cross):
    config = lwpr.LWPRConfig(n_in=2, max_rfs=16)
    X, Y = cross["X_stream"][:200], cross["Y_stream"][:200]
    first = lwpr.replay(config, X, Y, cross["X_test"][:10], [50, 200], dtype=jnp.float32)
    size = lwpr._replay_jit._cache_size()
    second = lwpr.replay(config, X[::-1], Y[::-1], cross["X_test"][10:20], [60, 150], dtype=jnp.float32)
    assert lwpr._replay_jit._cache_size() == size
    assert not np.allclose(np.asarray(first.y_pred), np.asarray(second.y_pred))
    # Continuing from a state equals one long replay.
    part = lwpr.replay(config, X[:100], Y[:100], dtype=jnp.float32)
    rest = lwpr.replay(config, X[100:], Y[100:], state=part.state)  # same shapes: compiled once
    np.testing.assert_array_equal(np.asarray(rest.y_pred), np.asarray(first.y_pred[100:]))


# ---------------------------------------------------------------------------------------------------
# Configuration errors


@pytest.mark.parametrize("kwargs, field", [
    (dict(n_in=0), "n_in"),
    (dict(n_in=2.0), "n_in"),
    (dict(max_rfs=0), "max_rfs"),
    (dict(init_D=-1.0), "init_D"),
    (dict(init_D=[[1.0, 2.0], [2.0, 1.0]]), "init_D"),  # symmetric, eigenvalues 3 and -1
    (dict(init_D=[[1.0, 0.5], [0.0, 1.0]]), "init_D"),  # not symmetric
    (dict(init_D=[1.0, 2.0, 3.0]), "init_D"),  # wrong size
    (dict(init_alpha=0.0), "init_alpha"),
    (dict(w_gen=0.0), "w_gen"),
    (dict(w_gen=1.0), "w_gen"),
    (dict(w_prune=1.5), "w_prune"),
    (dict(init_lambda=1.2), "init_lambda"),
    (dict(final_lambda=0.0), "final_lambda"),
    (dict(tau_lambda=-0.1), "tau_lambda"),
    (dict(init_S2=0.0), "init_S2"),
    (dict(add_threshold=-1.0), "add_threshold"),
    (dict(penalty=-1e-6), "penalty"),
    (dict(meta_rate=0.0), "meta_rate"),
    (dict(kernel="gauss"), "kernel"),
    (dict(norm_in=[1.0, 0.0]), "norm_in"),
    (dict(norm_out=float("nan")), "norm_out"),
    (dict(meta=1), "meta"),
])
def test_bad_config_names_the_field(kwargs, field):
    args = dict(n_in=2) | kwargs
    with pytest.raises(ValueError, match=rf"LWPRConfig\.{field}\b"):
        lwpr.LWPRConfig(**args)


def test_config_forms_and_hashable():
    spherical = lwpr.LWPRConfig(n_in=2, init_D=25.0)
    assert spherical.init_D == ((25.0, 0.0), (0.0, 25.0))
    assert lwpr.LWPRConfig(n_in=2, init_D=[25.0, 25.0]) == spherical
    assert lwpr.LWPRConfig(n_in=2, init_D=np.diag([25.0, 25.0])) == spherical
    assert hash(spherical) == hash(lwpr.LWPRConfig(n_in=2))
    assert dataclasses.asdict(spherical)["init_alpha"] == ((50.0, 50.0), (50.0, 50.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        spherical.w_gen = 0.2
    with pytest.raises(ValueError, match="jax_enable_x64"):
        lwpr.init(spherical, jnp.float64)


def test_bisquare_kernel_is_compact():
    config = lwpr.LWPRConfig(n_in=2, max_rfs=4, kernel="BiSquare")
    state = jax.jit(lambda s: lwpr.update(config, s, jnp.zeros(2), jnp.asarray(1.0))[0])(
        lwpr.init(config))
    activations = jax.jit(lambda x: lwpr.predict(config, state, x)[1])
    # w = (1 - q/4)² for q = xᵀDx < 4, else exactly 0 (D = 25 I: zero beyond |x| = 0.4).
    near, far = activations(jnp.array([0.2, 0.0])), activations(jnp.array([0.41, 0.0]))
    assert float(near[0]) == pytest.approx((1 - 25 * 0.04 / 4) ** 2, rel=1e-6)
    assert float(far[0]) == 0.0


def _stream(config, X, Y):
    """(states, y_fit, gated count) over a stream, in a freshly traced scan."""
    def step(state, xy):
        x, y = xy
        w, _, _ = lwpr._kernel(config, state.rfs, lwpr._normalise(config, x, state.rfs.c.dtype))
        n_gated = jnp.sum((jnp.arange(config.max_rfs) < state.n_rfs) & (w > lwpr._W_GATE))
        state, y_fit, _ = lwpr.update(config, state, x, y)
        return state, (y_fit, n_gated, state)

    return jax.jit(lambda X, Y: jax.lax.scan(step, lwpr.init(config, X.dtype), (X, Y))[1])(X, Y)


def test_gated_passes_equal_the_dense_update_of_every_slot(cross):
    """update_chunk > 0 (only the gated fields, that many at a time) is the dense update's arithmetic
    (float64, to the library parity's tolerances; the integer state exactly) on a stream where many
    more fields than one pass holds are gated at once (wide fields in 2-D), so the multi-pass path
    runs, and on the cross benchmark's lib_example setting."""
    cases = [(dict(max_rfs=64, init_D=2.0, w_gen=0.85), True), (dict(max_rfs=K_CROSS, **SETTINGS["lib_example"]), False)]
    with jax.enable_x64(True):
        for kw, crowded in cases:
            X = jnp.asarray(cross["X_stream"][:1500], jnp.float64)
            Y = jnp.asarray(cross["Y_stream"][:1500], jnp.float64)
            y_d, count, s_d = _stream(lwpr.LWPRConfig(n_in=2, **kw), X, Y)
            y_g, _, s_g = _stream(lwpr.LWPRConfig(n_in=2, update_chunk=16, **kw), X, Y)
            # XLA fuses a 16-slot vmap differently from a 64-slot one, so the last bit of a few
            # operations differs (1e-15) and the stream carries it on, as in the library parity:
            # the same tolerances as that parity.
            np.testing.assert_allclose(np.asarray(y_g), np.asarray(y_d), rtol=0, atol=PRED_ATOL)
            for a, b in zip(jax.tree.leaves(s_g), jax.tree.leaves(s_d)):
                a, b = np.asarray(a), np.asarray(b)
                if a.dtype.kind in "biu":
                    np.testing.assert_array_equal(a, b)  # counts, nreg, trustworthy: exactly
                else:
                    np.testing.assert_allclose(a, b, rtol=STATE_RTOL, atol=STATE_ATOL_REL * np.max(np.abs(b)) + 1e-300)
            assert int(jnp.max(s_g.n_rfs)) > 4  # fields were created, so there was something to gate
            if crowded:
                assert int(jnp.max(count)) > 2 * 16  # three passes or more did run
    with pytest.raises(ValueError, match="update_chunk"):
        lwpr.LWPRConfig(n_in=2, update_chunk=-1)


def test_gated_passes_in_float32_with_the_cerebellums_five_inputs():
    """The cerebellum's own setting (5 inputs, K = 128, its Table 2 hyper-parameters, float32) on a
    limit-cycle stream: the gated update keeps the dense one's field count at every step and its
    predictions to float32 rounding carried through the stream (1e-4 of the target's range)."""
    from mjx_fable.control import cerebellum

    t = np.arange(1500) * 0.01
    a = 2 * np.pi * 1.2 * t
    X = jnp.asarray(np.stack([0.5 * np.sin(a), 0.5 * np.cos(a), 0.4 * np.sin(2 * a), 0.3 * np.cos(a + 1), 0.2 * np.sin(3 * a)], -1)
                    * 8.0, jnp.float32)
    Y = jnp.asarray(0.3 * np.sin(a + 0.5), jnp.float32)
    dense = cerebellum.CerebellumConfig().lwpr_config()
    y_d, count, s_d = _stream(dense, X, Y)
    y_g, _, s_g = _stream(dataclasses.replace(dense, update_chunk=16), X, Y)
    np.testing.assert_array_equal(np.asarray(s_g.n_rfs), np.asarray(s_d.n_rfs))
    np.testing.assert_allclose(np.asarray(y_g), np.asarray(y_d), rtol=0, atol=1e-4 * 0.6)
    assert int(s_d.n_rfs[-1]) > 16 and int(jnp.max(count)) > 1  # many fields, several gated at once


def test_active_prefix_passes_under_nested_vmap(cross):
    """The passes' count is the batch's largest field count (a custom_vmap rule folds each vmap's axis
    into the operands): a (2, 3) batch of models under two nested vmaps, each on its own slice of the
    stream so their field counts differ, with update_chunk = 4 equals each model's dense update alone
    (float64, the library parity's tolerances; the counts exactly)."""
    kw = dict(n_in=2, max_rfs=32, init_D=2.0, w_gen=0.85)
    with jax.enable_x64(True):
        X = jnp.asarray(cross["X_stream"][:1200], jnp.float64).reshape(2, 3, 200, 2)
        Y = jnp.asarray(cross["Y_stream"][:1200], jnp.float64).reshape(2, 3, 200)
        chunked = lwpr.LWPRConfig(update_chunk=4, **kw)
        batched = jax.jit(jax.vmap(jax.vmap(lambda x, y: _stream(chunked, x, y))))(X, Y)
        counts = set()
        for i in range(2):
            for j in range(3):
                y_d, _, s_d = _stream(lwpr.LWPRConfig(**kw), X[i, j], Y[i, j])
                np.testing.assert_allclose(np.asarray(batched[0][i, j]), np.asarray(y_d), rtol=0, atol=PRED_ATOL)
                for a, b in zip(jax.tree.leaves(jax.tree.map(lambda v: v[i, j], batched[2])), jax.tree.leaves(s_d)):
                    a, b = np.asarray(a), np.asarray(b)
                    if a.dtype.kind in "biu":
                        np.testing.assert_array_equal(a, b)
                    else:
                        np.testing.assert_allclose(a, b, rtol=STATE_RTOL, atol=STATE_ATOL_REL * np.max(np.abs(b)) + 1e-300)
                counts.add(int(s_d.n_rfs[-1]))
        assert len(counts) > 1 and max(counts) > 4  # the models differ, and more than one pass ran
