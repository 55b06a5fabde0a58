"""Tests of mjx_fable.genome: Tables 1-2 literally, the reflected search map, decode and the dict I/O."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_fable import genome
from mjx_fable.control import cpg
from mjx_fable.control.pid import PIDParams

# Tables 1 and 2 of Massi et al. 2019, copied by hand: name -> (published initial, min, max).
TABLES = {
    "mu_front": (1.58, 0.5, 1.56), "mu_hind": (0.88, 0.5, 1.56), "omega": (5, 1, 10),
    "phase_12": (0.001, 0, 6), "phase_23": (1.14, 0, 6), "phase_34": (4.35, 0, 6),
    "duty_1": (0.12, 0, 0.9), "duty_2": (0.75, 0, 0.9), "duty_3": (0.40, 0, 0.9), "duty_4": (0.85, 0, 0.9),
    "offset_lf_deg": (-20.8, -60, 60), "offset_rf_deg": (18.53, -60, 60),
    "offset_lh_deg": (-17.96, -60, 60), "offset_rh_deg": (52.72, -60, 60),
    "kp": (0.81, 0.5, 1), "ki": (0.005, 0.001, 0.009), "kd": (0.040, 0.02, 0.06),
}
KW = dict(fixed_pid=genome.FIXED_PID, coupling=5.0, gamma=5.0)


@pytest.fixture(params=[True, False], ids=["adapt_after_evo", "adapt_in_evo"])
def spec(request):
    return genome.genome_spec(evolve_pid=request.param)


def test_names_and_sizes():
    full, cpg_only = genome.genome_spec(True), genome.genome_spec(False)
    assert full.size == 17 and cpg_only.size == 14
    assert cpg_only.names == genome.CPG_NAMES and full.names == genome.CPG_NAMES + ("kp", "ki", "kd")
    assert genome.CPG_NAMES[:3] == ("mu_front", "mu_hind", "omega")
    assert genome.CPG_NAMES[-4:] == ("offset_lf_deg", "offset_rf_deg", "offset_lh_deg", "offset_rh_deg")


def test_bounds_and_initial_values_equal_tables_1_and_2():
    spec = genome.genome_spec(True)
    assert set(spec.names) == set(TABLES)
    for i, name in enumerate(spec.names):
        published, lo, hi = TABLES[name]
        assert spec.lower[i] == lo and spec.upper[i] == hi, name
        expected_initial = min(published, hi)  # only mu_front is outside its box (clipped)
        assert spec.initial[i] == expected_initial, name


def test_front_mu_clip_is_recorded():
    assert genome.TABLE1_INITIAL_RAW["mu_front"] == 1.58
    assert genome.INITIAL["mu_front"] == 1.56
    assert genome.CLIPPED_INITIAL == {"mu_front": (1.58, 1.56)}
    assert "1.58" in genome.__doc__ and "1.56" in genome.__doc__
    assert {k: genome.TABLE1_INITIAL_RAW[k] for k in genome.CPG_NAMES if k != "mu_front"} == {
        k: genome.INITIAL[k] for k in genome.CPG_NAMES if k != "mu_front"}


def test_fixed_pid_is_table2():
    np.testing.assert_allclose([genome.FIXED_PID.kp, genome.FIXED_PID.ki, genome.FIXED_PID.kd],
                               [0.81, 0.005, 0.040], rtol=1e-7)


def test_reflection_is_identity_on_unit_interval_and_lands_in_bounds():
    z = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_array_equal(genome.reflect(jnp.asarray(z, jnp.float32)), z.astype(np.float32))
    big = jnp.asarray(np.random.default_rng(1).normal(0.0, 50.0, size=10_000), jnp.float32)
    r = np.asarray(genome.reflect(big))
    assert np.all((r >= 0.0) & (r <= 1.0))
    # Mirror images at the bounds and period 2.
    np.testing.assert_allclose(genome.reflect(jnp.array([-0.2, 1.3, 2.25, -1.75, 3.0, -4.0])),
                               [0.2, 0.7, 0.25, 0.25, 1.0, 0.0], atol=1e-6)


def test_reflection_is_continuous():
    z = np.linspace(-5.0, 5.0, 200_001)
    r = np.asarray(genome.reflect(jnp.asarray(z, jnp.float32)))
    assert np.max(np.abs(np.diff(r))) <= 1.01 * (z[1] - z[0])  # slope +-1, no jumps (clip would pass this)
    assert np.ptp(r[z > 1.5][:1000]) > 0  # but unlike clipping, no flat plateau beyond a bound


def test_to_physical_maps_any_real_vector_into_bounds(spec):
    z = jax.random.normal(jax.random.key(0), (500, spec.size)) * 3.0
    x = np.asarray(jax.jit(jax.vmap(lambda v: genome.to_physical(spec, v)))(z))
    slack = 1e-6 * (spec.upper - spec.lower)  # float32 rounding of lower + range * 1
    assert np.all(x >= spec.lower - slack) and np.all(x <= spec.upper + slack)
    for row in x[:5]:
        genome.validate_physical(spec, row)  # accepted, despite float32 round-off at the edges


def test_round_trip_on_random_in_bound_vectors(spec):
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        xs = spec.lower + (spec.upper - spec.lower) * rng.uniform(size=(200, spec.size))
        zs = jax.jit(jax.vmap(lambda x: genome.to_search(spec, x)))(xs)
        assert np.all((np.asarray(zs) >= 0) & (np.asarray(zs) <= 1))
        back = jax.jit(jax.vmap(lambda z: genome.to_physical(spec, z)))(zs)
        np.testing.assert_allclose(back, xs, rtol=1e-14, atol=1e-14)  # float64: a few ulps
        z = genome.to_search(spec, xs[0])  # eager, concrete (validated) path
        np.testing.assert_allclose(genome.to_search(spec, genome.to_physical(spec, z)), z, atol=1e-14)
    # float32: the default evolution dtype; error a few ulps of the range.
    x = spec.lower + (spec.upper - spec.lower) * rng.uniform(size=spec.size)
    z32 = genome.to_search(spec, x.astype(np.float32))
    assert z32.dtype == jnp.float32
    np.testing.assert_allclose(genome.to_physical(spec, z32), x, rtol=0, atol=1e-5 * 120)


def test_initial_search_decodes_to_the_initial_genome(spec):
    z0 = genome.initial_search(spec)
    assert z0.shape == (spec.size,)
    np.testing.assert_allclose(genome.to_physical(spec, z0), spec.initial, rtol=1e-6, atol=1e-6)


def test_to_search_rejects_out_of_bounds_naming_the_parameter(spec):
    x = spec.initial.copy()
    x[spec.names.index("duty_3")] = 0.95
    with pytest.raises(ValueError, match="duty_3"):
        genome.to_search(spec, x)
    x = spec.initial.copy()
    x[spec.names.index("mu_front")] = genome.TABLE1_INITIAL_RAW["mu_front"]  # the published 1.58
    with pytest.raises(ValueError, match="mu_front"):
        genome.to_search(spec, x)
    x[spec.names.index("mu_front")] = np.nan
    with pytest.raises(ValueError, match="mu_front"):
        genome.validate_physical(spec, x)


def test_decode_shapes_units_and_phase_chain(spec):
    x = spec.initial.copy()
    x[spec.names.index("offset_rh_deg")] = -45.0
    cp, pp = genome.decode(spec, jnp.asarray(x, jnp.float32), **KW)
    assert isinstance(cp, cpg.CPGParams) and isinstance(pp, PIDParams)
    shapes = {k: v.shape for k, v in cp._asdict().items()}
    assert shapes == {"mu": (4,), "omega": (4,), "psi": (4, 4), "duty": (4,), "offset": (4,),
                      "coupling": (), "gamma": ()}
    assert all(v.dtype == jnp.float32 for v in (*cp, *pp))
    np.testing.assert_allclose(cp.mu, [1.56, 1.56, 0.88, 0.88], rtol=1e-6)  # [front, front, hind, hind]
    np.testing.assert_allclose(cp.omega, [5.0] * 4)
    np.testing.assert_allclose(cp.duty, [0.12, 0.75, 0.40, 0.85], rtol=1e-6)
    np.testing.assert_allclose(cp.offset, np.radians([-20.8, 18.53, -17.96, -45.0]), rtol=1e-6)  # deg->rad
    np.testing.assert_allclose([cp.coupling, cp.gamma], [5.0, 5.0])
    psi = np.asarray(cp.psi, np.float64)
    np.testing.assert_allclose([psi[0, 1], psi[1, 2], psi[2, 3]], [0.001, 1.14, 4.35], rtol=1e-6)
    wrap = lambda a: np.angle(np.exp(1j * a))
    for i in range(4):
        for j in range(4):
            for k in range(4):
                assert abs(wrap(psi[i, j] + psi[j, k] - psi[i, k])) < 1e-5, (i, j, k)
    expected_pid = [0.81, 0.005, 0.040]
    np.testing.assert_allclose([pp.kp, pp.ki, pp.kd], expected_pid, rtol=1e-6)


def test_decode_takes_pid_from_genome_only_when_evolved():
    full, cpg_only = genome.genome_spec(True), genome.genome_spec(False)
    x = full.initial.copy()
    x[-3:] = [0.6, 0.002, 0.05]
    _, pp = genome.decode(full, jnp.asarray(x), **KW)
    np.testing.assert_allclose([pp.kp, pp.ki, pp.kd], [0.6, 0.002, 0.05], rtol=1e-6)
    other = PIDParams(jnp.asarray(0.7), jnp.asarray(0.003), jnp.asarray(0.03))
    _, pp = genome.decode(cpg_only, jnp.asarray(cpg_only.initial), fixed_pid=other, coupling=5.0, gamma=5.0)
    np.testing.assert_allclose([pp.kp, pp.ki, pp.kd], [0.7, 0.003, 0.03], rtol=1e-6)


def test_decode_is_jit_vmap_able_and_matches_per_item(spec):
    z = jax.random.uniform(jax.random.key(3), (8, spec.size), minval=-0.5, maxval=1.5)
    batched = jax.jit(jax.vmap(lambda v: genome.decode(spec, genome.to_physical(spec, v), **KW)))(z)
    assert batched[0].psi.shape == (8, 4, 4) and batched[1].kp.shape == (8,)
    for b in (0, 5):
        single = genome.decode(spec, genome.to_physical(spec, z[b]), **KW)
        for got, want in zip(jax.tree.leaves(batched), jax.tree.leaves(single)):
            np.testing.assert_allclose(got[b], want, rtol=1e-6, atol=1e-6)


def test_decode_follows_float64_input():
    spec = genome.genome_spec(True)
    with jax.enable_x64(True):
        cp, pp = genome.decode(spec, jnp.asarray(spec.initial, jnp.float64), **KW)
        assert all(v.dtype == jnp.float64 for v in (*cp, *pp))
        np.testing.assert_allclose(cp.offset[0], math.radians(-20.8), rtol=1e-15)


def test_dict_round_trip_and_errors_name_the_key(spec):
    d = genome.as_dict(spec, spec.initial)
    assert list(d) == list(spec.names) and all(type(v) is float for v in d.values())
    assert d["offset_lf_deg"] == -20.8
    np.testing.assert_array_equal(genome.from_dict(spec, d), spec.initial)
    with pytest.raises(ValueError, match=r"missing key\(s\) \['omega'\]"):
        genome.from_dict(spec, {k: v for k, v in d.items() if k != "omega"})
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['offset_lf'\]"):  # a typo of a name
        genome.from_dict(spec, {**d, "offset_lf": 1.0})
    with pytest.raises(ValueError, match="phase_23"):
        genome.from_dict(spec, {**d, "phase_23": 6.5})
    with pytest.raises(ValueError, match="duty_2"):
        genome.from_dict(spec, {**d, "duty_2": "fast"})


def test_spec_is_hashable_immutable_and_compared_by_value():
    a, b = genome.genome_spec(True), genome.genome_spec(True)
    assert a == b and hash(a) == hash(b) and a != genome.genome_spec(False)
    with pytest.raises(ValueError):
        a.lower[0] = 0.0  # read-only array
    f = jax.jit(genome.to_physical, static_argnums=0)
    np.testing.assert_allclose(f(a, jnp.full(17, 0.5)), (a.lower + a.upper) / 2, rtol=1e-6)
    with pytest.raises(ValueError, match="mu_hind"):
        genome.GenomeSpec(names=("mu_hind",), lower=np.array([0.5]), upper=np.array([1.56]),
                          initial=np.array([2.0]))
