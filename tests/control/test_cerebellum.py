"""Cerebellum (ULMs = LWPR + Purkinje layer, Eqs. 5-10): one step equals its composition by hand,
Purkinje weights follow their fields through creation and pruning, vmap equals a loop, overflow is
counted, and in a rollout it learns: the tracking error drops below the PID's and u_lwpr takes over."""

import dataclasses
import importlib.util
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from mjx_fable import config, control, genome, robot, rollout
from mjx_fable.control import cerebellum, lwpr

_SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "validate_physics.py"
_spec = importlib.util.spec_from_file_location("validate_physics", _SCRIPT)
vp = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vp)

CFG = cerebellum.CerebellumConfig()
# The unit tests run the paper's hyper-parameters at a small capacity: every slot is computed every
# step, so K sets the cost, and nothing tested here depends on it.
# Eq. 10 as the paper writes it (u_im in full from the first step); the fade-in has its own cases.
SPEC = cerebellum.make_spec(dataclasses.replace(CFG, max_rfs=16, output_ramp=0.0), robot.MOTOR_LIMIT)
# Pruning is off at the library's default w_prune = 1. With w_prune just above w_gen and inputs in a
# box of +-0.6 rad, 300 steps create ~30 fields and prune ~50 times (measured), exercising both moves.
PRUNING = cerebellum.CerebellumSpec(
    lwpr=lwpr.LWPRConfig(n_in=cerebellum.N_IN, max_rfs=40, init_D=2.0, w_gen=0.6, w_prune=0.65),
    beta=0.07, motor_limit=robot.MOTOR_LIMIT, output_ramp=0.0)
PRUNING_BOX = 0.6


def _stream(key, n, box=1.2):
    """n random control steps: theta_ref, q_meas (4,) ~ U(-box, box) rad, u_fb (4,) ~ N(0, 0.5^2) N m."""
    k1, k2, k3 = jax.random.split(key, 3)
    return (jax.random.uniform(k1, (n, 4), minval=-box, maxval=box),
            jax.random.uniform(k2, (n, 4), minval=-box, maxval=box),
            0.5 * jax.random.normal(k3, (n, 4)))


def _run(spec, state, theta, q, u):
    """The cerebellum fed a stream with one lax.scan; returns the final state."""
    def body(s, inp):
        return cerebellum.step(spec, s, *inp)[0], None
    return jax.lax.scan(body, state, (theta, q, u))[0]


_run_jit = jax.jit(_run, static_argnums=0)
_ulm_jit = jax.jit(cerebellum.ulm_step, static_argnums=0)


def _trained_leg():
    state = _run_jit(SPEC, cerebellum.init(SPEC), *_stream(jax.random.key(0), 300))
    leg = jax.tree.map(lambda a: a[1], state)  # leg 2's machine, trained on 300 steps
    assert int(leg.lwpr.n_rfs) >= 2
    # A non-trivial Purkinje layer, so Eq. 8 is tested with weights that differ per field, large enough
    # that the command passes the motor limit (so the clipped and unclipped targets differ).
    n = int(leg.lwpr.n_rfs)
    # The newest field as if it had seen too few samples to be trustworthy (n_data <= 2 n_in), so the
    # two choices of p_k differ at its centre.
    rfs = leg.lwpr.rfs._replace(trustworthy=leg.lwpr.rfs.trustworthy.at[n - 1].set(False))
    return leg._replace(lwpr=leg.lwpr._replace(rfs=rfs), r=jnp.where(jnp.arange(16) < n, jnp.linspace(1.0, 2.5, 16), 0.0),
                        w_dcn=jnp.float32(-0.2), dcn=jnp.float32(0.3), t=jnp.float32(2.0))


def _by_hand(spec, leg, x, u_fb):
    """One ULM step in float64 NumPy from lwpr's prediction, per the spec's choices (cerebellum module)."""
    y, p_all = lwpr.predict(spec.lwpr, leg.lwpr, x)  # Eq. 7 and every active field's p_k (Eq. 5)
    _, p_trusted = lwpr.predict_weights(spec.lwpr, leg.lwpr, x)  # the fields that entered y
    p = np.asarray(p_trusted if spec.purkinje_fields == "trusted" else p_all, np.float64)
    g = 1.0 if spec.output_ramp == 0.0 else min(1.0, float(leg.t) / spec.output_ramp)  # the fade-in of u_im
    r = (1.0 - spec.purkinje_leak) * np.asarray(leg.r, np.float64)  # the leak, before Eq. 9
    teach = spec.beta * u_fb * p  # Eq. 9
    if spec.purkinje_antiwindup:  # no teaching while the limit clips the command the way u_fb pushes
        u_try = u_fb + g * (float(y) + np.sum(((r + teach) if spec.purkinje_order == "after" else r) * p))
        if abs(u_try) > 1.56 and u_fb * u_try > 0:
            teach = 0.0 * teach
    r_new = r + teach
    c = np.sum((r_new if spec.purkinje_order == "after" else r) * p)  # Eq. 8
    if spec.purkinje_output == "dcn":  # LWPRandC_class.py L88-95, alpha = 1
        w, prev = float(leg.w_dcn), float(leg.dcn)
        w += cerebellum.DCN_LTP * c * (1 - 1 / (prev + 1)) - cerebellum.DCN_LTD * (1 - c)
        c = c * w
    y, c = g * float(y), g * c  # what enters the command
    u_raw = u_fb + y + c  # Eq. 10
    u_t = np.clip(u_raw, -1.56, 1.56)
    target = u_raw if spec.lwpr_target == "unclipped" else u_t
    model, _, _ = lwpr.update(spec.lwpr, leg.lwpr, x, jnp.float32(target))
    return y, c, u_t, r_new, model, p_all, p_trusted


@pytest.mark.parametrize("choices", [
    {},  # the defaults: the authors' code but for the clipped target
    {"purkinje_order": "before"}, {"purkinje_fields": "all"}, {"lwpr_target": "unclipped"},
    {"purkinje_output": "dcn"}, {"purkinje_leak": 0.01}, {"purkinje_antiwindup": True},
    {"purkinje_antiwindup": True, "purkinje_order": "before"},
    {"purkinje_order": "before", "purkinje_fields": "all", "lwpr_target": "clipped"},  # main before issue 17
    {"output_ramp": 5.0},  # the default fade-in, 2 s into it (the leg's clock): u_im at 0.4
    {"output_ramp": 1.5},  # past its end: u_im in full
])
def test_ulm_step_equals_the_composition_by_hand(choices):
    spec = dataclasses.replace(SPEC, **choices)
    leg = _trained_leg()
    # x at the newest (untrusted) field's centre, where the two choices of p_k differ.
    newest = int(leg.lwpr.n_rfs) - 1
    x = leg.lwpr.rfs.c[newest]
    u_fb = jnp.float32(0.6)
    new, (u_lwpr, u_pl, u_t) = _ulm_jit(spec, leg, x, u_fb, None, 0.02)
    np.testing.assert_allclose(new.t, 2.02, rtol=1e-6)  # the clock advanced by one control period
    y, c, u_t_hand, r_hand, model, p_all, p_trusted = _by_hand(spec, leg, x, 0.6)
    assert np.any(np.asarray(p_all) != np.asarray(p_trusted))  # the premise of the "fields" choice
    # the premise of the "target" choice
    assert abs(0.6 + y + c) > 1.56 or spec.purkinje_output == "dcn" or spec.output_ramp > 2.0
    # float32 sums of <= 16 terms of size <= 3: rounding well below 1e-5.
    np.testing.assert_allclose(u_lwpr, y, atol=1e-6)
    np.testing.assert_allclose(u_pl, c, atol=1e-5)
    np.testing.assert_allclose(u_t, u_t_hand, atol=1e-5)
    for a, b in zip(jax.tree.leaves(new.lwpr), jax.tree.leaves(model)):
        np.testing.assert_allclose(a, b, atol=1e-5, rtol=1e-5)
    # The step created no field here (x is a field's centre) or created one with r = 0.
    n_old = int(leg.lwpr.n_rfs)
    np.testing.assert_allclose(new.r[:n_old], r_hand[:n_old], atol=1e-6)
    assert np.all(np.asarray(new.r[n_old:]) == 0.0)
    if spec.purkinje_output == "dcn":
        np.testing.assert_allclose(new.dcn, c, atol=1e-6)
    else:
        assert float(new.w_dcn) == float(leg.w_dcn) and float(new.dcn) == float(leg.dcn)


def test_the_choices_change_the_step():
    """Each choice, flipped alone from the defaults, changes the command or the model (no dead option)."""
    leg = _trained_leg()
    x = leg.lwpr.rfs.c[int(leg.lwpr.n_rfs) - 1]
    base_state, base_out = _ulm_jit(SPEC, leg, x, jnp.float32(0.6))
    for change in ({"purkinje_order": "before"}, {"purkinje_fields": "all"}, {"lwpr_target": "unclipped"},
                   {"purkinje_output": "dcn"}, {"purkinje_leak": 0.0}, {"purkinje_antiwindup": True}):
        state, out = _ulm_jit(dataclasses.replace(SPEC, **change), leg, x, jnp.float32(0.6))
        moved = max(float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
                    for a, b in zip(jax.tree.leaves((state, out)), jax.tree.leaves((base_state, base_out))))
        assert moved > 1e-4, change


def test_purkinje_weights_follow_their_fields_through_creation_and_pruning():
    """Fields are identified by their centre (fixed at creation); each weight must move with it."""
    spec = PRUNING
    theta, q, u = _stream(jax.random.key(1), 300, PRUNING_BOX)
    leg = jax.tree.map(lambda a: a[0], cerebellum.init(spec))
    predict = jax.jit(lambda s, x: lwpr.predict_weights(spec.lwpr, s, x))
    created = pruned = 0
    for t in range(theta.shape[0]):
        x = cerebellum.inputs(theta[t], q[t])[0]
        _, p = predict(leg.lwpr, x)
        r_taught = np.asarray((1 - spec.purkinje_leak) * leg.r + spec.beta * u[t, 0] * p)  # leak, Eq. 9, before any move
        c_old, n_old = np.asarray(leg.lwpr.rfs.c), int(leg.lwpr.n_rfs)
        leg, _ = _ulm_jit(spec, leg, x, u[t, 0])
        c_new, n_new = np.asarray(leg.lwpr.rfs.c), int(leg.lwpr.n_rfs)
        r_new = np.asarray(leg.r)
        for j in range(n_new):
            same = np.flatnonzero(np.all(c_old[:n_old] == c_new[j], axis=1))
            if same.size:  # an old field, possibly moved: it keeps its weight
                np.testing.assert_allclose(r_new[j], r_taught[same[0]], atol=1e-7)
            else:  # a new field starts at r = 0
                assert r_new[j] == 0.0
        assert np.all(r_new[n_new:] == 0.0)  # empty slots, including one just vacated by pruning
        created += int(leg.lwpr.n_rfs) > n_old
    pruned = int(leg.lwpr.n_pruned)
    assert created >= 5 and pruned >= 3, (created, pruned)  # both paths were exercised


def test_update_with_origin_maps_slots():
    """lwpr.update_with_origin's map agrees with the centres, and update is its first three outputs."""
    cfg = PRUNING.lwpr
    state = lwpr.init(cfg)
    xs = jax.random.uniform(jax.random.key(2), (200, cfg.n_in), minval=-PRUNING_BOX, maxval=PRUNING_BOX)
    ys = jnp.sin(3.0 * xs[:, 0])
    upd = jax.jit(lambda s, x, y: lwpr.update_with_origin(cfg, s, x, y))
    plain = jax.jit(lambda s, x, y: lwpr.update(cfg, s, x, y))
    moved = 0
    for x, y in zip(xs, ys):
        new, y_fit, w_max, origin = upd(state, x, y)
        ref = plain(state, x, y)
        np.testing.assert_array_equal(ref[1], y_fit)
        np.testing.assert_array_equal(ref[0].rfs.c, new.rfs.c)
        c_old, c_new, origin = np.asarray(state.rfs.c), np.asarray(new.rfs.c), np.asarray(origin)
        n_new = int(new.n_rfs)
        for j in range(cfg.max_rfs):
            if origin[j] >= 0:
                assert j < n_new and np.array_equal(c_new[j], c_old[origin[j]])
                moved += origin[j] != j
            else:
                assert j >= n_new or np.array_equal(c_new[j], np.asarray(x, np.float32))
        state = new
    assert moved >= 1 and int(state.n_pruned) >= 1


def test_vmap_over_legs_and_robots_equals_a_loop():
    theta, q, u = _stream(jax.random.key(3), 60)
    base = _run_jit(SPEC, cerebellum.init(SPEC), theta, q, u)
    # Two robots: the trained state and a fresh one, stepped together.
    states = jax.tree.map(lambda a, b: jnp.stack([a, b]), base, cerebellum.init(SPEC))
    th, qq, uu = theta[0] * 0.5, q[0] * 0.7, u[0]
    batched = jax.jit(jax.vmap(lambda s: cerebellum.step(SPEC, s, th, qq, uu)))(states)
    x = cerebellum.inputs(th, qq, SPEC.lwpr_inputs)
    for b in range(2):
        for leg in range(4):
            s = jax.tree.map(lambda a: a[b, leg], states)
            one, outs = _ulm_jit(SPEC, s, x[leg], uu[leg])
            got = jax.tree.map(lambda a: a[b, leg], batched[0])
            for a1, a2 in zip(jax.tree.leaves(one), jax.tree.leaves(got)):
                np.testing.assert_allclose(a1, a2, atol=1e-6)
            for name, v in zip(("u_lwpr", "u_pl", "u_t"), outs):
                np.testing.assert_allclose(v, getattr(batched[1], name)[b, leg], atol=1e-6)


@pytest.mark.parametrize("source", cerebellum.LWPR_INPUTS)
def test_a_legs_input_row_is_its_own_reference_then_the_four_measured_or_desired_angles(source):
    """Section 2.2: leg i's ULM sees x = (theta_ref_i, q_meas_1, ..., q_meas_4) ("measured"); with
    cerebellum.lwpr_inputs = "desired" x = (theta_ref_i, theta_ref_1, ..., theta_ref_4). The rows are
    built here by hand, with values that are all distinct, so any swap of columns, legs or source shows."""
    spec = dataclasses.replace(SPEC, lwpr_inputs=source)
    theta = np.array([0.11, 0.22, 0.33, 0.44], np.float32)
    q = np.array([-0.51, -0.62, -0.73, -0.84], np.float32)
    angles = q if source == "measured" else theta
    by_hand = np.array([[theta[i], *angles] for i in range(4)], np.float32)
    np.testing.assert_array_equal(cerebellum.inputs(jnp.asarray(theta), jnp.asarray(q), source), by_hand)
    # And the four-leg step feeds each ULM exactly its row: step equals ulm_step on the hand-built rows,
    # from a trained state (the prediction and the update both depend on x).
    state = _run_jit(spec, cerebellum.init(spec), *_stream(jax.random.key(5), 60))
    u = jnp.array([0.3, -0.2, 0.5, -0.4])
    new, out = jax.jit(lambda s: cerebellum.step(spec, s, jnp.asarray(theta), jnp.asarray(q), u))(state)
    for leg in range(4):
        one, (u_lwpr, u_pl, u_t) = _ulm_jit(spec, jax.tree.map(lambda a: a[leg], state), jnp.asarray(by_hand[leg]), u[leg])
        for a1, a2 in zip(jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda a: a[leg], new))):
            np.testing.assert_allclose(a1, a2, atol=1e-6)
        for name, v in zip(("u_lwpr", "u_pl", "u_t"), (u_lwpr, u_pl, u_t)):
            np.testing.assert_allclose(v, getattr(out, name)[leg], atol=1e-6, err_msg=f"{name} leg {leg}")
    assert float(jnp.max(jnp.abs(out.u_lwpr))) > 1e-3  # the prediction is not trivially 0 (x matters)
    assert cerebellum.CerebellumConfig().lwpr_inputs == "desired"  # the default since issue 25


def test_the_fade_in_needs_the_clock_and_reaches_one():
    spec = cerebellum.make_spec(cerebellum.CerebellumConfig(max_rfs=4), robot.MOTOR_LIMIT)
    assert spec.output_ramp == 5.0  # the default since issue 25 (docs/decisions.md, "Fading the cerebellum in")
    with pytest.raises(ValueError, match="output_ramp.*control period dt"):
        cerebellum.step(spec, cerebellum.init(spec), jnp.zeros(4), jnp.zeros(4), jnp.zeros(4))
    g = [float(cerebellum.gain(spec, jnp.float32(t))) for t in (0.0, 1.0, 5.0, 60.0)]
    np.testing.assert_allclose(g, [0.0, 0.2, 1.0, 1.0], atol=1e-7)
    assert float(cerebellum.gain(dataclasses.replace(spec, output_ramp=0.0), jnp.float32(0.0))) == 1.0
    with pytest.raises(ValueError, match="cerebellum.output_ramp"):
        cerebellum.CerebellumConfig(output_ramp=-1.0)


def test_overflow_is_counted_not_fatal():
    tiny = cerebellum.make_spec(cerebellum.CerebellumConfig(max_rfs=2, output_ramp=0.0), robot.MOTOR_LIMIT)
    state = _run_jit(tiny, cerebellum.init(tiny), *_stream(jax.random.key(4), 200))
    assert np.all(np.asarray(state.lwpr.n_rfs) == 2)
    assert np.all(np.asarray(state.lwpr.n_overflow) > 0)
    _, out = jax.jit(lambda s: cerebellum.step(tiny, s, jnp.full(4, 0.2), jnp.full(4, -0.9), jnp.ones(4)))(state)
    assert all(np.all(np.isfinite(v)) for v in out)


@pytest.mark.parametrize("override, key", [
    ("cerebellum.beta=-0.1", "cerebellum.beta"),
    ("cerebellum.max_rfs=0", "cerebellum.max_rfs"),
    ("cerebellum.w_gen=1.5", "cerebellum.w_gen"),
    ("cerebellum.init_D=-1.0", "cerebellum.init_D"),
    ("cerebellum.init_alpha=0.0", "cerebellum.init_alpha"),
    ("cerebellum.add_threshold=0.0", "cerebellum.add_threshold"),
    ("cerebellum.w_prune=0.5", "cerebellum.w_prune"),
    ("cerebellum.lwpr_target=applied", "cerebellum.lwpr_target"),
    ("cerebellum.purkinje_order=during", "cerebellum.purkinje_order"),
    ("cerebellum.purkinje_fields=some", "cerebellum.purkinje_fields"),
    ("cerebellum.purkinje_output=dcm", "cerebellum.purkinje_output"),
    ("cerebellum.purkinje_leak=1.0", "cerebellum.purkinje_leak"),
    ("cerebellum.update_D=maybe", "cerebellum.update_D"),
    ("robot.actuator=servo", "robot.actuator"),
    ("rollout.controller=lqr", "rollout.controller"),
    ("rollout.rmse_window_start=0.005", "rollout.rmse_window_start"),
    ("rollout.rmse_window_start=130.0", "rollout.rmse_window_start"),
])
def test_bad_config_names_the_key(override, key):
    with pytest.raises(config.ConfigError, match=key.replace(".", r"\.")):
        config.load(None, [override])


def test_paper_hyper_parameters():
    lc = CFG.lwpr_config()
    assert lc.init_D == tuple(tuple(0.7 * (i == j) for j in range(5)) for i in range(5))
    assert lc.init_alpha == tuple((500.0,) * 5 for _ in range(5))
    assert (lc.w_gen, lc.add_threshold, CFG.beta) == (0.6, 0.95, 0.07)
    defaults = lwpr.LWPRConfig(n_in=5)
    for name in ("w_prune", "init_lambda", "final_lambda", "tau_lambda", "penalty", "meta", "diag_only",
                 "kernel", "norm_in", "norm_out", "init_S2"):
        assert getattr(lc, name) == getattr(defaults, name), name
    # The authors' code (LWPRandC_class.py L48-50): diag_only on, meta off (the library's defaults) and
    # update_D off (the library learns D by default).
    assert defaults.update_D and not lc.update_D and lc.diag_only and not lc.meta
    assert (CFG.lwpr_target, CFG.purkinje_order, CFG.purkinje_fields, CFG.purkinje_output) == (
        "clipped", "after", "trusted", "pl")  # the target: a measured departure (docs/decisions.md)
    assert (CFG.purkinje_leak, CFG.purkinje_antiwindup) == (1e-3, False)  # the leak: a measured departure


# ------------------------------------------------------------------------------------------ rollouts
LEARN_S = 10.0  # s; see test_it_learns for why not the paper's 60 s
LEARN_WINDOW_S = 5.0  # s; the RMSE is compared over LEARN_WINDOW_S..LEARN_S
CORNER_S = 0.5  # s, horizon of the corner check
CORNER_K = 2  # receptive fields per leg there: small, so that overflow happens and must be harmless
CORNER_INIT_D = 50.0  # narrow fields (1/rad^2; Table 2's 0.7 covers the 0.5 s of references with one field)
# (name, hip damping N m s/rad, noise fraction, friction): the extremes of the paper's robot population.
CORNER_VARIANTS = (("low_damping_noisy_slippery", 0.08, 0.10, 0.3), ("high_damping_grippy", 0.25, 0.0, 1.0),
                   ("noisy_frictionless", 0.15, 0.10, 0.0))


def _table1_initial(rcfg):
    g14 = genome.genome_spec(evolve_pid=False)
    c, p = genome.decode(g14, genome.to_physical(g14, genome.initial_search(g14)), fixed_pid=genome.FIXED_PID,
                         coupling=rcfg.coupling, gamma=rcfg.gamma)
    return rollout.Params(c, p)


def _nominal_run(controller):
    rc = robot.RobotConfig()
    rcfg = rollout.RolloutConfig(duration=LEARN_S, controller=controller, rmse_window_start=LEARN_WINDOW_S)
    m = robot.load_model(rc)
    spec = rollout.for_call(rollout.make_spec(rc, rcfg, m), 1)
    v = robot.make_variant(0.15, 0.0, ((0.0, 1.0),))
    mv = robot.apply_variant(mjx.put_model(m), spec.index, v)
    return jax.jit(lambda k: rollout.rollout(spec, mv, v, _table1_initial(rcfg), k)[0])(jax.random.key(0))


def test_it_learns():
    """Table 1's initial gait on the nominal robot: with the cerebellum the error after learning is
    lower, u_lwpr's share grows and u_fb's shrinks (the paper's Fig. 5A/B and E/F trends).

    Measured (2-core CPU, float32, the default config since issue 25: gazebo_effort, the LWPR indexed by
    the desired angles, u_im faded in over the first 5 s, K = 32, no overflow): RMSE over 5-10 s PID alone
    0.148 rad, PID + cerebellum 0.103 rad (ratio 0.70); shares (fb, lwpr, pl) whole run (0.377, 0.493,
    0.130), window (0.276, 0.586, 0.138); without the fade-in 0.096 rad and (0.340, 0.546, 0.115). (Before issue 25, direct actuator and measured inputs: 0.590 vs 0.176 rad.) 10 s instead of
    60 s: the run costs ~2 s instead of ~13 s per controller and the gap is there after 5 s. The bound 0.8
    leaves room for platform rounding; a cerebellum that learns nothing is the PID (ratio 1).
    """
    pid_only, cereb = _nominal_run("pid"), _nominal_run("pid+cerebellum")
    assert not bool(pid_only.invalid) and not bool(cereb.invalid)
    assert float(cereb.rmse_window) < 0.8 * float(pid_only.rmse_window), (cereb.rmse_window, pid_only.rmse_window)
    assert int(np.sum(cereb.n_overflow)) == 0  # the default capacity suffices here
    # The whole run's ratio is a mediant of the first part's and the window's, so window > whole run
    # means the share grew from the first part to the window (and < means it shrank).
    fb, lw = 0, 1
    assert float(cereb.share_window[lw]) > 0.5 and float(cereb.share_window[lw]) > float(cereb.share[lw]) > 0.4
    assert float(cereb.share_window[fb]) < float(cereb.share[fb])
    np.testing.assert_allclose(pid_only.share, [1.0, 0.0, 0.0], atol=1e-6)


@pytest.fixture(scope="module")
def corners():
    """Corner genomes x extreme robots, CORNER_S seconds, tiny capacity, one jitted call (made twice)."""
    rc = robot.RobotConfig()
    rcfg = rollout.RolloutConfig(duration=CORNER_S, controller="pid+cerebellum")
    m = robot.load_model(rc)
    spec = rollout.for_call(rollout.make_spec(rc, rcfg, m, cerebellum.CerebellumConfig(max_rfs=CORNER_K, init_D=CORNER_INIT_D)), 1)
    names, x = vp.corner_genomes(n_random=2, seed=0)
    params = vp.decode_genomes(x, rcfg)
    variants = robot.stack_variants([robot.make_variant(c, n, ((0.0, mu),)) for _, c, n, mu in CORNER_VARIANTS])
    model_b, in_axes = robot.batch_model(mjx.put_model(m), spec.index, variants)
    evaluate = rollout.make_evaluate(spec, in_axes)
    first = jax.device_get(evaluate(model_b, variants, params, jax.random.key(0))[0])
    second = jax.device_get(evaluate(model_b, variants, params, jax.random.key(0))[0])
    return names, first, second


def test_no_nan_at_the_corners_and_overflow_is_harmless(corners):
    names, met, _ = corners
    bad = [(names[i], CORNER_VARIANTS[j][0]) for i, j in zip(*np.nonzero(met.invalid))]
    assert not bad, f"invalid rollouts: {bad}"
    for name in ("rmse", "rmse_window", "share", "share_window", "distance"):
        assert np.all(np.isfinite(getattr(met, name))), name
    assert np.all(met.n_rfs_max <= CORNER_K) and np.all(met.n_rfs_max >= 1)
    assert np.sum(met.n_overflow) > 0  # the capacity was exceeded, counted, and nothing broke


def test_state_is_fresh_in_every_rollout(corners):
    """The ULMs are created empty inside every rollout (controller.init), so nothing learnt survives an
    evaluation: a second call on the same inputs gives the same results, bit for bit."""
    fresh = control.make("pid+cerebellum").init(jnp.float32).cerebellum
    assert np.all(np.asarray(fresh.lwpr.n_rfs) == 0) and not np.any(np.asarray(fresh.r))
    _, first, second = corners
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)
