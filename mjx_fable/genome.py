"""The genome: Table 1 (CPG) and Table 2 (PID) of Massi et al. 2019, and the map from search space.

A genome is a vector of physical values in the units of the tables (mu in rad^2, omega in rad/s, phase
shifts in rad, duty cycles dimensionless, offsets in **degrees**, PID gains in N m/rad, N m/(rad s),
N m s/rad). `decode` turns it into `CPGParams` and `PIDParams` (offsets converted to radians).

Search space. evosax strategies are unbounded and minimise. The strategy searches z in R^n; each
coordinate maps linearly from [0, 1] to [lower, upper], and outside [0, 1] it is first reflected by the
triangle wave of period 2::

    reflect(z) = 1 - |((z mod 2) - 1)|        (identity on [0, 1], reflect(-0.2) = 0.2, reflect(1.3) = 0.7)

so `to_physical` is total, continuous and lands in the box for every real z. Mirroring at the bounds is
the usual CMA-ES boundary handling: a sample that overshoots a bound by a comes back at distance a inside,
so the fitness landscape seen by the strategy has no plateau. Clipping instead would map a whole half-line
to the bound (a flat region where ranking carries no information and the step size drifts). Mapping every
coordinate to [0, 1] also gives the strategy equally scaled coordinates, so one initial sigma fits all.

Table 1 inconsistency: the initial front-leg amplitude mu = 1.58 lies outside its own bounds [0.5, 1.56].
`INITIAL` stores the clipped 1.56; `TABLE1_INITIAL_RAW` keeps the published 1.58.
"""

import dataclasses
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from mjx_fable.control import cpg
from mjx_fable.control.pid import PIDParams
from mjx_fable.robot import N_LEGS

Array = jax.Array

CPG_NAMES = (
    "mu_front", "mu_hind", "omega", "phase_12", "phase_23", "phase_34",
    "duty_1", "duty_2", "duty_3", "duty_4",
    "offset_lf_deg", "offset_rf_deg", "offset_lh_deg", "offset_rh_deg",
)
PID_NAMES = ("kp", "ki", "kd")

# Table 1 (CPG, published initial values) and Table 2 (PID; initial = adapt-in-evo's fixed gains).
TABLE1_INITIAL_RAW = {
    "mu_front": 1.58, "mu_hind": 0.88, "omega": 5.0,
    "phase_12": 0.001, "phase_23": 1.14, "phase_34": 4.35,
    "duty_1": 0.12, "duty_2": 0.75, "duty_3": 0.40, "duty_4": 0.85,
    "offset_lf_deg": -20.8, "offset_rf_deg": 18.53, "offset_lh_deg": -17.96, "offset_rh_deg": 52.72,
}
TABLE2_INITIAL = {"kp": 0.81, "ki": 0.005, "kd": 0.040}
TABLE2_RESULT_AFTER_EVO = {"kp": 0.86, "ki": 0.005, "kd": 0.022}  # adapt-after-evo's evolved gains
# Table 1's "Results" columns: the paper's two evolved gaits, each with its gains (Table 2's result for
# adapt-after-evo, the fixed gains for adapt-in-evo), as physical parameter dicts.
TABLE1_RESULTS = {
    "adapt_after_evo": {
        "mu_front": 1.04, "mu_hind": 0.69, "omega": 4.9, "phase_12": 1.19, "phase_23": 5.9, "phase_34": 1.4,
        "duty_1": 0.88, "duty_2": 0.57, "duty_3": 0.84, "duty_4": 0.9,
        "offset_lf_deg": -12.73, "offset_rf_deg": 36.58, "offset_lh_deg": 57.24, "offset_rh_deg": 8.64,
        **TABLE2_RESULT_AFTER_EVO,
    },
    "adapt_in_evo": {
        "mu_front": 1.46, "mu_hind": 0.71, "omega": 8.57, "phase_12": 0.38, "phase_23": 3.42, "phase_34": 3.32,
        "duty_1": 0.29, "duty_2": 0.73, "duty_3": 0.28, "duty_4": 0.69,
        "offset_lf_deg": 22.3, "offset_rf_deg": -10.9, "offset_lh_deg": 52.47, "offset_rh_deg": 26.79,
        **TABLE2_INITIAL,
    },
}

BOUNDS = {
    "mu_front": (0.5, 1.56), "mu_hind": (0.5, 1.56), "omega": (1.0, 10.0),
    "phase_12": (0.0, 6.0), "phase_23": (0.0, 6.0), "phase_34": (0.0, 6.0),
    "duty_1": (0.0, 0.9), "duty_2": (0.0, 0.9), "duty_3": (0.0, 0.9), "duty_4": (0.0, 0.9),
    "offset_lf_deg": (-60.0, 60.0), "offset_rf_deg": (-60.0, 60.0),
    "offset_lh_deg": (-60.0, 60.0), "offset_rh_deg": (-60.0, 60.0),
    "kp": (0.5, 1.0), "ki": (0.001, 0.009), "kd": (0.02, 0.06),
}

# Initial genome inside the bounds: Table 1 with mu_front clipped from 1.58 to its upper bound 1.56.
INITIAL = {
    **{k: min(max(v, BOUNDS[k][0]), BOUNDS[k][1]) for k, v in TABLE1_INITIAL_RAW.items()},
    **TABLE2_INITIAL,
}
CLIPPED_INITIAL = {k: (TABLE1_INITIAL_RAW[k], INITIAL[k])
                   for k in CPG_NAMES if TABLE1_INITIAL_RAW[k] != INITIAL[k]}
"""Initial values changed to fit the bounds, name -> (published, used): {"mu_front": (1.58, 1.56)}."""

FIXED_PID = PIDParams(**{k: jnp.asarray(v) for k, v in TABLE2_INITIAL.items()})
"""adapt-in-evo's fixed gains (Table 2), float32 scalars."""

# Relative slack when checking a physical vector against the bounds: float32 round-off of
# lower + (upper - lower) * z can land a few ulps outside the box.
_BOUNDS_RTOL = 1e-5


@dataclasses.dataclass(frozen=True, eq=False)
class GenomeSpec:
    """Static description of the genome: names, bounds and initial values, each shape=(size,).

    Hashable and compared by value, so it can be a static argument of `jax.jit`. Arrays are read-only.
    """

    names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    initial: np.ndarray

    def __post_init__(self):
        for field in ("lower", "upper", "initial"):
            arr = np.array(getattr(self, field), dtype=np.float64)
            if arr.shape != (len(self.names),):
                raise ValueError(f"GenomeSpec.{field}: shape {arr.shape}, expected ({len(self.names)},)")
            arr.setflags(write=False)
            object.__setattr__(self, field, arr)
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"GenomeSpec.names: duplicate names in {self.names}")
        for i, name in enumerate(self.names):
            if not self.lower[i] < self.upper[i]:
                raise ValueError(f"GenomeSpec: {name} has lower {self.lower[i]} >= upper {self.upper[i]}")
        validate_physical(self, self.initial)

    @property
    def size(self) -> int:
        return len(self.names)

    def _key(self):
        return (self.names, self.lower.tobytes(), self.upper.tobytes(), self.initial.tobytes())

    def __eq__(self, other):
        return isinstance(other, GenomeSpec) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())


def genome_spec(evolve_pid: bool) -> GenomeSpec:
    """The genome of one configuration.

    Args:
        evolve_pid: True for adapt-after-evo (14 CPG + kp, ki, kd = 17 dims), False for adapt-in-evo
            (14 CPG dims; the PID uses `FIXED_PID`).
    """
    names = CPG_NAMES + (PID_NAMES if evolve_pid else ())
    return GenomeSpec(
        names=names,
        lower=np.array([BOUNDS[n][0] for n in names]),
        upper=np.array([BOUNDS[n][1] for n in names]),
        initial=np.array([INITIAL[n] for n in names]),
    )


def reflect(z: Array) -> Array:
    """Triangle wave of period 2 onto [0, 1]: exactly z on [0, 1], mirrored at 0 and 1 outside."""
    tri = 1.0 - jnp.abs(jnp.mod(z, 2.0) - 1.0)
    return jnp.where((z >= 0.0) & (z <= 1.0), z, tri)


def _float(x) -> Array:
    x = jnp.asarray(x)
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


def to_physical(spec: GenomeSpec, z: Array) -> Array:
    """Search vector -> physical genome: lower + (upper - lower) * reflect(z).

    Args:
        spec: genome spec (static).
        z: shape=(size,), any real values. jit/vmap-able; dtype follows z (ints become float32).

    Returns:
        shape=(size,), in [lower, upper], units of Tables 1-2.
    """
    z = _float(z)
    lower = jnp.asarray(spec.lower, z.dtype)
    upper = jnp.asarray(spec.upper, z.dtype)
    return lower + (upper - lower) * reflect(z)


def validate_physical(spec: GenomeSpec, x) -> None:
    """Raise ValueError naming the first parameter of a concrete genome that lies outside its bounds.

    Args:
        spec: genome spec.
        x: shape=(size,), concrete (NumPy or non-traced JAX) physical genome.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape != (spec.size,):
        raise ValueError(f"genome: shape {x.shape}, expected ({spec.size},) for {spec.names}")
    slack = _BOUNDS_RTOL * (spec.upper - spec.lower)
    for i, name in enumerate(spec.names):
        if not (spec.lower[i] - slack[i] <= x[i] <= spec.upper[i] + slack[i]):  # also rejects NaN
            raise ValueError(f"genome: {name} = {x[i]} outside [{spec.lower[i]}, {spec.upper[i]}]")


def to_search(spec: GenomeSpec, x) -> Array:
    """Physical genome -> search vector, the exact inverse of `to_physical` inside the bounds.

    Args:
        spec: genome spec.
        x: shape=(size,), physical values. Concrete input is validated (ValueError naming the parameter if
            out of bounds); traced input is not checked.

    Returns:
        shape=(size,), in [0, 1].
    """
    if not isinstance(x, jax.core.Tracer):
        validate_physical(spec, x)
    x = _float(x)
    lower = jnp.asarray(spec.lower, x.dtype)
    upper = jnp.asarray(spec.upper, x.dtype)
    return (x - lower) / (upper - lower)


def initial_search(spec: GenomeSpec) -> Array:
    """The initial genome (Table 1, clipped; Table 2) as a search vector, shape=(size,), default float."""
    return to_search(spec, jnp.asarray(spec.initial, jnp.asarray(0.0).dtype))


def decode(spec: GenomeSpec, x_phys: Array, *, fixed_pid: PIDParams, coupling, gamma
           ) -> tuple[cpg.CPGParams, PIDParams]:
    """Physical genome -> controller parameters (jit/vmap-able: spec static, x_phys traced).

    Args:
        spec: genome spec (static).
        x_phys: shape=(size,), physical genome (e.g. `to_physical(spec, z)`).
        fixed_pid: gains used when the spec does not contain kp, ki, kd (adapt-in-evo).
        coupling: scalar, CPG coupling gain w (config, not evolved).
        gamma: scalar, CPG radius gain (config, not evolved).

    Returns:
        (CPGParams, PIDParams) in x_phys's dtype: mu per leg [front, front, hind, hind]; omega broadcast to
        4 legs; psi = phase_matrix(locked_phases(phase_12, phase_23, phase_34)); duty (4,); offsets in
        rad; PID gains shape=() from the genome or from fixed_pid.
    """
    x = _float(x_phys)
    dtype = x.dtype
    idx = {name: i for i, name in enumerate(spec.names)}
    get = lambda name: x[idx[name]]
    mu_f, mu_h = get("mu_front"), get("mu_hind")
    cpg_params = cpg.CPGParams(
        mu=jnp.stack([mu_f, mu_f, mu_h, mu_h]),
        omega=jnp.broadcast_to(get("omega"), (N_LEGS,)),
        psi=cpg.phase_matrix(cpg.locked_phases(get("phase_12"), get("phase_23"), get("phase_34"))),
        duty=jnp.stack([get(f"duty_{i}") for i in range(1, 5)]),
        offset=jnp.stack([get(f"offset_{leg}_deg") for leg in ("lf", "rf", "lh", "rh")]) * (math.pi / 180.0),
        coupling=jnp.asarray(coupling, dtype),
        gamma=jnp.asarray(gamma, dtype),
    )
    if all(name in idx for name in PID_NAMES):
        pid_params = PIDParams(kp=get("kp"), ki=get("ki"), kd=get("kd"))
    else:
        pid_params = PIDParams(*(jnp.asarray(g, dtype) for g in fixed_pid))
    return cpg_params, pid_params


def as_dict(spec: GenomeSpec, x_phys) -> dict[str, float]:
    """Concrete physical genome -> {name: value} in table units (for the best-genome JSON)."""
    x = np.asarray(x_phys, dtype=np.float64)
    if x.shape != (spec.size,):
        raise ValueError(f"genome: shape {x.shape}, expected ({spec.size},) for {spec.names}")
    return {name: float(v) for name, v in zip(spec.names, x)}


def from_dict(spec: GenomeSpec, d: Mapping[str, float]) -> np.ndarray:
    """{name: value} -> physical genome, shape=(size,) float64, in spec order.

    Raises:
        ValueError naming the key if a key is missing, unknown, not a number, or out of bounds.
    """
    missing = [n for n in spec.names if n not in d]
    if missing:
        raise ValueError(f"genome: missing key(s) {missing}; expected {list(spec.names)}")
    unknown = [k for k in d if k not in spec.names]
    if unknown:
        raise ValueError(f"genome: unknown key(s) {unknown}; expected {list(spec.names)}")
    values = []
    for name in spec.names:
        v = d[name]
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            # (float(true) is 1.0 and float("4") is 4.0: a genome file holds numbers, nothing read as one)
            raise ValueError(f"genome: {name} = {v!r} is not a number")
        values.append(float(v))
    x = np.array(values)
    validate_physical(spec, x)
    return x
