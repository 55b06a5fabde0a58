"""Experiment configuration: small frozen dataclasses composed here, validated once.

A config file is YAML with one section per component (`robot`, `rollout`, `pid`, `cerebellum`,
`variants`, `evolve`)
plus `name`. The defaults of the dataclasses are the paper's adapt-after-evo protocol, so every command
runs with no file at all; `configs/adapt_after_evo.yaml` writes the same values out. Overrides are
`section.key=value` strings (values parsed as YAML). Unknown keys, wrong types and out-of-range
values raise `ConfigError` naming the key (defined in mjx_fable.errors, so that lower modules raise it
without importing this one; re-exported here). Traced code never sees these objects: the command layer
turns them into params and static ints.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from pathlib import Path
from typing import Any

import jax
import yaml

from mjx_fable import files
from mjx_fable import robot as robot_lib
from mjx_fable.control.cerebellum import CerebellumConfig
from mjx_fable.errors import ConfigError
from mjx_fable.genome import BOUNDS, TABLE2_INITIAL
from mjx_fable.robot import RobotConfig, check_cone_friction
from mjx_fable.rollout import RolloutConfig


MU_MAX = max(BOUNDS["mu_front"][1], BOUNDS["mu_hind"][1])  # rad, the largest CPG amplitude (Table 1)

# evosax strategies usable by name in `evolve.strategy`: the distribution-based ones that take
# (population_size, solution), an initial mean and `std_init`.
# xNES is left out: evosax 0.3.2's xNES starts with both std = std_init and B = std_init * I (an
# effective initial step of std_init**2) and updates B by an elementwise exponential, which keeps B
# diagonal forever, so it is neither xNES nor correctly scaled (docs/decisions.md).
# evosax class names usable in `evolve.strategy`. Open_ES steps its mean with optax's Adam at
# evolve.learning_rate; RandomSearch draws every generation uniformly over the whole genome box (the
# baseline that learns nothing). xNES is left out: evosax 0.3.2 squares its initial step size.
STRATEGIES = {"CMA_ES": "CMA_ES", "Sep_CMA_ES": "Sep_CMA_ES", "SNES": "SNES", "Open_ES": "Open_ES",
              "RandomSearch": "RandomSearch"}


@dataclasses.dataclass(frozen=True)
class PIDConfig:
    """The PID gains: fixed when `evolve.evolve_pid` is false, else CMA-ES's starting point (Table 2)."""

    kp: float = TABLE2_INITIAL["kp"]
    ki: float = TABLE2_INITIAL["ki"]
    kd: float = TABLE2_INITIAL["kd"]

    def __post_init__(self):
        for name in ("kp", "ki", "kd"):
            if getattr(self, name) < 0:
                raise ConfigError(f"pid.{name}: must be >= 0, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class VariantsConfig:
    """The robots each individual is evaluated on during evolution: robot i has hip_damping[i] and
    noise_level[i]; every robot meets every ground friction in `friction`. Fitness = mean distance."""

    hip_damping: tuple[float, ...] = (robot_lib.NOMINAL_DAMPING,)
    noise_level: tuple[float, ...] = (0.0,)
    friction: tuple[float, ...] = (1.0,)
    # Robust evolution (beyond the paper): random_robots > 0 replaces hip_damping / noise_level by that
    # many robots drawn from random_seed, damping ~ U(random_damping), noise ~ U(random_noise) (the
    # robustness grid's population, experiments.robot_population); each meets every friction.
    random_robots: int = 0
    random_seed: int = 0
    random_damping: tuple[float, ...] = robot_lib.PERTURBED_DAMPING
    random_noise: tuple[float, ...] = robot_lib.PERTURBED_NOISE

    def robots(self) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """(hip_damping, noise_level) of the evaluation robots."""
        if not self.random_robots:
            return self.hip_damping, self.noise_level
        d, n = robot_lib.random_robots(jax.random.key(self.random_seed), self.random_robots,
                             tuple(self.random_damping), tuple(self.random_noise))
        return tuple(float(x) for x in d), tuple(float(x) for x in n)

    @property
    def n_robots(self) -> int:
        return self.random_robots or len(self.hip_damping)

    def __post_init__(self):
        if len(self.hip_damping) != len(self.noise_level) or not self.hip_damping:
            raise ConfigError(
                "variants.hip_damping and variants.noise_level: need the same, non-zero length, got "
                f"{len(self.hip_damping)} and {len(self.noise_level)}"
            )
        if not self.friction:
            raise ConfigError("variants.friction: needs at least one value")
        for key, values, lo, hi in (
            ("hip_damping", self.hip_damping, 0.0, robot_lib.MAX_DAMPING),
            ("noise_level", self.noise_level, 0.0, 1.0),
            ("friction", self.friction, 0.0, 5.0),
        ):
            for v in values:
                if not lo <= v <= hi:
                    raise ConfigError(f"variants.{key}: values must lie in [{lo}, {hi}], got {v}")
        if not 0 <= self.random_robots <= 100_000:
            raise ConfigError(f"variants.random_robots: must lie in [0, 100000], got {self.random_robots}")
        if self.random_seed < 0:
            raise ConfigError(f"variants.random_seed: must be >= 0, got {self.random_seed}")
        for key, r, lo, hi in (("random_damping", self.random_damping, 0.0, 10.0), ("random_noise", self.random_noise, 0.0, 1.0)):
            if len(r) != 2 or not lo <= r[0] <= r[1] <= hi:
                raise ConfigError(f"variants.{key}: must be (low, high) with {lo} <= low <= high <= {hi}, got {list(r)}")


MAX_FITNESS_DRAWS = 1000


@dataclasses.dataclass(frozen=True)
class EvolveConfig:
    """The evolution loop. sigma_init is in the normalised search space, where [0, 1] spans each
    parameter's bounds (0.3 of the range, Hansen 2006's advice for a box). n_runs independent
    strategy states step in lockstep (the sweep axis S, docs/architecture.md); the paper is n_runs = 1."""

    strategy: str = "CMA_ES"
    generations: int = 16
    population: int = 10
    sigma_init: float = 0.3
    evolve_pid: bool = True
    n_runs: int = 1
    seed: int = 0
    # How an individual's distances over its variants become one score: "mean" (the paper) or
    # "quantile" (the fitness_quantile-quantile over the variants: a robust, worst-case-leaning score).
    fitness: str = "mean"
    fitness_quantile: float = 0.25
    # What a rollout that flipped over scores: "ignore" (its distance over the whole window, the paper's
    # plain distance) or "until_fall" (the distance it had covered when the torso first flipped).
    fitness_fall: str = "until_fall"
    # Encoder-noise draws per individual and variant: its score is the statistic above over all its
    # variants x fitness_draws rollouts, evaluated in the same vmapped call (1: one draw, the paper).
    fitness_draws: int = 1
    learning_rate: float = 0.05  # Open_ES only: optax Adam's step on the mean (normalised search space)
    # Split each generation's population over all of jax.devices() (jax.sharding); population must be a
    # multiple of the device count.
    shard: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ConfigError(f"evolve.learning_rate: must be > 0, got {self.learning_rate}")
        if self.strategy == "Open_ES" and self.population % 2:
            raise ConfigError(f"evolve.population: Open_ES samples antithetic pairs, so it must be even, got {self.population}")
        if self.fitness not in ("mean", "quantile"):
            raise ConfigError(f"evolve.fitness: must be mean or quantile, got {self.fitness!r}")
        if self.fitness_fall not in ("ignore", "until_fall"):
            raise ConfigError(f"evolve.fitness_fall: must be ignore or until_fall, got {self.fitness_fall!r}")
        if isinstance(self.fitness_draws, bool) or not isinstance(self.fitness_draws, int) \
                or not 1 <= self.fitness_draws <= MAX_FITNESS_DRAWS:
            raise ConfigError(f"evolve.fitness_draws: must be an integer in [1, {MAX_FITNESS_DRAWS}], got {self.fitness_draws!r}")
        if not 0.0 <= self.fitness_quantile <= 1.0:
            raise ConfigError(f"evolve.fitness_quantile: must lie in [0, 1], got {self.fitness_quantile}")
        if self.strategy not in STRATEGIES:
            raise ConfigError(f"evolve.strategy: must be one of {sorted(STRATEGIES)}, got {self.strategy!r}")
        if self.generations < 1:
            raise ConfigError(f"evolve.generations: must be >= 1, got {self.generations}")
        if self.population < 2:
            raise ConfigError(f"evolve.population: must be >= 2, got {self.population}")
        if not 0.0 < self.sigma_init <= 2.0:
            raise ConfigError(f"evolve.sigma_init: must lie in (0, 2], got {self.sigma_init}")
        if self.n_runs < 1:
            raise ConfigError(f"evolve.n_runs: must be >= 1, got {self.n_runs}")
        if not 0 <= self.seed < 2**32:
            raise ConfigError(f"evolve.seed: must lie in [0, 2**32), got {self.seed}")


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    name: str = "adapt_after_evo"
    robot: RobotConfig = RobotConfig()
    rollout: RolloutConfig = RolloutConfig()
    pid: PIDConfig = PIDConfig()
    cerebellum: CerebellumConfig = CerebellumConfig()
    variants: VariantsConfig = VariantsConfig()
    evolve: EvolveConfig = EvolveConfig()

    def __post_init__(self):
        """Checks that span sections: times are whole control steps, the CPG's Euler step is stable; the
        name is a safe folder name (it names the run folder, runs/<name>_<time>)."""
        check_name(self.name, "name")
        dt = self.robot.control_period
        r = self.rollout
        for key, value in (("duration", r.duration), ("window_start", r.window_start), ("window_end", r.window_end),
                           ("rmse_window_start", r.rmse_window_start)):
            if value is not None and abs(value / dt - round(value / dt)) > 1e-6:
                raise ConfigError(f"rollout.{key}: must be a whole number of control periods ({dt} s), got {value}")
        try:
            check_cone_friction(self.robot.cone, self.variants.friction, "variants.friction")
        except ValueError as e:
            raise ConfigError(str(e)) from None
        _, noise = self.variants.robots() if not self.variants.random_robots else ((), self.variants.random_noise)
        if self.evolve.fitness_draws > 1 and max(noise) <= 0.0:
            raise ConfigError(
                f"evolve.fitness_draws={self.evolve.fitness_draws} draws each robot's encoder noise that many times, but "
                "every evolution robot has none (variants.noise_level 0), so the draws would be copies of one rollout: "
                "give the robots encoder noise (variants.noise_level, or variants.random_robots with random_noise)")
        n = round(r.duration / dt)
        if r.trace_every and n % r.trace_every:
            raise ConfigError(f"rollout.trace_every: must divide the number of control steps ({n}), got {r.trace_every}")
        # Explicit Euler of Eqs. 1-2 at dt (cpg.step): stable while gamma * mu * dt < 1 (mu at most Table
        # 1's bound, MU_MAX) and 2 * w * dt < 1.
        if not r.gamma * MU_MAX * dt < 1.0:
            raise ConfigError(f"rollout.gamma: gamma * {MU_MAX:g} * control_period must be < 1 (Euler stability), "
                              f"got {r.gamma}")
        if not 2.0 * r.coupling * dt < 1.0:
            raise ConfigError(f"rollout.coupling: 2 * coupling * control_period must be < 1 (Euler stability), got {r.coupling}")


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(key: str, value: Any, tp) -> Any:
    """Check `value` against the annotation `tp` (bool, int, float, str, tuple[float, ...], X | None)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(key, value, inner)
    if origin is tuple:
        (inner, _) = typing.get_args(tp)
        items = value if isinstance(value, (list, tuple)) else [value]
        return tuple(_coerce(f"{key}[{i}]", v, inner) for i, v in enumerate(items))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-3" (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported type {_type_name(tp)}")


def build_section(cls, data: dict, prefix: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"unknown config key {where}{unknown[0]} (known: {', '.join(sorted(fields))})")
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kwargs[name] = build_section(tp, value, key)
        else:
            kwargs[name] = _coerce(key, value, tp)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as e:  # component validators name their section themselves
        raise ConfigError(str(e)) from None


def _set_path(data: dict, dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = data
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {dotted}: {p} is not a section")
    node[parts[-1]] = value


# Bounds on a YAML document (a config file, an override's value): the tool's own files are a few kB, a
# handful of levels deep and a few hundred values. Beyond these a document is refused before it is
# built: an alias bomb (a few lines whose aliases expand to billions of values) or deep nesting (which
# would exhaust Python's recursion) is one line naming the bound, not a hang or a traceback.
MAX_YAML_BYTES = 1_000_000
MAX_YAML_DEPTH = 32  # levels of nested sections and lists
MAX_YAML_VALUES = 100_000  # values after expanding aliases


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader that refuses a duplicate key in a mapping (YAML forbids them; PyYAML would keep
    the last one silently) and nesting deeper than MAX_YAML_DEPTH (while composing, before recursion runs
    out)."""

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(None, None, f"nested more than {MAX_YAML_DEPTH} levels deep",
                                                  self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = {}
            for key_node, _ in node.value:
                if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = (key_node.tag, key_node.value)
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key_node.value!r} (first at line {seen[key] + 1}); each key "
                        "may appear once", key_node.start_mark)
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep)


def _expanded_values(node, memo: dict, open_: set) -> int:
    """Values in a composed YAML node with every alias expanded (memoised per node, so an alias bomb is
    counted in time linear in its text)."""
    if id(node) in memo:
        return memo[id(node)]
    if id(node) in open_:
        raise yaml.composer.ComposerError(None, None, "an alias refers to the node that holds it (a recursive "
                                          "document)", node.start_mark)
    open_.add(id(node))
    n = 1
    if isinstance(node, yaml.SequenceNode):
        n += sum(_expanded_values(v, memo, open_) for v in node.value)
    elif isinstance(node, yaml.MappingNode):
        n += sum(_expanded_values(k, memo, open_) + _expanded_values(v, memo, open_) for k, v in node.value)
    open_.discard(id(node))
    memo[id(node)] = n
    return n


def safe_yaml(text: str):
    """yaml.safe_load with duplicate keys refused and the document's size bounded (MAX_YAML_BYTES,
    MAX_YAML_DEPTH, MAX_YAML_VALUES); a violation raises yaml.YAMLError (with its mark where it has one)."""
    if len(text) > MAX_YAML_BYTES:
        raise yaml.YAMLError(f"{len(text):,} characters, more than the {MAX_YAML_BYTES:,} a config may hold")
    loader = _BoundedLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        n = _expanded_values(node, {}, set())
        if n > MAX_YAML_VALUES:
            raise yaml.composer.ComposerError(None, None, f"expands to {n:,} values (through its aliases), more "
                                              f"than the {MAX_YAML_VALUES:,} a config may hold", node.start_mark)
        return loader.construct_document(node)
    finally:
        loader.dispose()


def _yaml_problem(e: yaml.YAMLError) -> str:
    """A YAML error as ' at line L column C: problem'."""
    where = getattr(e, "problem_mark", None)
    at = f" at line {where.line + 1} column {where.column + 1}" if where is not None else ""
    problem = getattr(e, "problem", None) or (str(e).splitlines() or [type(e).__name__])[0]
    return f"{at}: {problem}"


def parse_overrides(overrides: list[str]) -> dict:
    out: dict = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        try:
            value = safe_yaml(raw)
        except yaml.YAMLError as e:
            shown = raw if len(raw) <= 60 else raw[:57] + "..."
            raise ConfigError(f"override {key}: cannot parse value {shown!r}{_yaml_problem(e)}") from None
        _set_path(out, key.strip(), value)
    return out


def merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load(path: str | Path | None = None, overrides: list[str] = ()) -> ExperimentConfig:
    """Defaults <- YAML file (if given) <- overrides; validated."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        data = read_yaml(path)
        if ARMS_KEY in data:
            raise ConfigError(f"config file {path}: is a sweep (it has an `{ARMS_KEY}` section), and this command "
                              "takes one run's config: give an arm's own config.yaml (OUT/ARM/config.yaml of the "
                              f"sweep) or a file without `{ARMS_KEY}`")
    data = merge(data, parse_overrides(list(overrides)))
    return build_section(ExperimentConfig, data, "")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A sweep: named arms, each a whole experiment config, evolved in lockstep (docs/architecture.md, "The sweep axis"). A sweep file is an experiment file plus `arms: {name: {section: {key: value}}}`; each arm is
    the file's sections with its own overrides on top. Arms may differ in anything (genome, controller,
    population, runs, seed) except `evolve.generations`, which lockstep shares."""

    name: str
    arms: tuple[tuple[str, ExperimentConfig], ...]

    def arm(self, name: str) -> ExperimentConfig:
        return dict(self.arms)[name]


_ARM_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")  # no '.': arms.NAME.key=value splits on dots


def check_name(name: str, key: str) -> str:
    """A name that becomes a path (a run's, a sweep's, an arm's): letters, digits, '_' or '-', starting with
    a letter or digit (no '/', no '..': the folder stays where the tool puts it)."""
    if not isinstance(name, str) or not _ARM_NAME.match(name):
        raise ConfigError(f"{key}: must be letters, digits, '_' or '-' (it names a folder), got {name!r}")
    return name


_RESERVED_ARM_NAMES = ("checkpoint", "sweep")  # would sit beside out/checkpoint.npz and out/sweep.yaml
ARMS_KEY = "arms"


def read_yaml(path: Path) -> dict:
    """A config file's mapping, its `format_version` (written by the tool's dumps) checked and removed."""
    if not path.exists():
        raise ConfigError(f"config file not found: {path}")
    try:
        text = files.read_text(path, "config file")
    except files.FileError as e:
        raise ConfigError(str(e)) from None
    try:
        data = safe_yaml(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {path}: not valid YAML{_yaml_problem(e)}") from None
    if data is None:
        raise ConfigError(f"config file {path}: holds no settings (only comments or blank lines)")
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: expected a mapping at the top level, found {type(data).__name__}")
    try:
        files.check_version(data, path, "config file")
    except files.FileError as e:
        raise ConfigError(str(e)) from None
    data = dict(data)
    if data.pop(files.VERSION_KEY, None) is not None:
        data = as_it_ran(data)
    return data


# Keys added after files of the current format were first written, with the behaviour such a file's run had
# before the key existed (its default then), by section: a resolved config.yaml / sweep.yaml / study.yaml
# (written by the tool, with every key it knew) that lacks one is read as it ran, not with today's default.
AS_IT_RAN = {
    # issue 25: the LWPR read the measured angles; u_im went into the command in full from the first step
    "cerebellum": {"lwpr_inputs": "measured", "output_ramp": 0.0},
    "study": {"selection": "paper"},  # issue 25: adapt-in-evo's winner as scored, adapt-after-evo's by 1 draw
}


def as_it_ran(data: dict) -> dict:
    """A resolved file's mapping with AS_IT_RAN's values where its sections lack those keys (every arm's)."""
    def fill(doc: dict) -> dict:
        doc = dict(doc)
        for section, keys in AS_IT_RAN.items():
            if isinstance(doc.get(section), dict):
                doc[section] = {**keys, **doc[section]}
        return doc

    data = fill(data)
    if isinstance(data.get(ARMS_KEY), dict):
        data[ARMS_KEY] = {k: fill(v) if isinstance(v, dict) else v for k, v in data[ARMS_KEY].items()}
    return data


def is_sweep(path: str | Path | None) -> bool:
    """Whether a config file describes a sweep (has an `arms` section)."""
    return path is not None and ARMS_KEY in read_yaml(Path(path))


def load_sweep(path: str | Path, overrides: list[str] = ()) -> SweepConfig:
    """A sweep file <- overrides. `section.key=value` applies to every arm, `arms.NAME.section.key=value`
    to one arm. Each arm is validated as a whole config; errors name `arms.NAME.section.key`."""
    path = Path(path)
    return sweep_from_data(read_yaml(path), overrides, f"config file {path}", path.stem)


def sweep_from_data(data: dict, overrides: list[str] = (), source: str = "sweep", default_name: str = "sweep") -> SweepConfig:
    """load_sweep on an already-read mapping (`source` names it in errors)."""
    data = dict(data)
    arms_data = data.pop(ARMS_KEY, None)
    if not isinstance(arms_data, dict) or not arms_data:
        raise ConfigError(f"{source}: {ARMS_KEY} must map arm names to their overrides, got {arms_data!r}")
    arms_data = {str(k): v for k, v in arms_data.items()}
    extra = parse_overrides(list(overrides))
    arm_extra = extra.pop(ARMS_KEY, {})
    if not isinstance(arm_extra, dict):
        raise ConfigError(f"override {ARMS_KEY}: expected {ARMS_KEY}.NAME.section.key=value, got {arm_extra!r}")
    arm_extra = {str(k): v for k, v in arm_extra.items()}
    unknown = sorted(set(arm_extra) - set(arms_data))
    if unknown:
        raise ConfigError(f"override {ARMS_KEY}.{unknown[0]}: no such arm (arms: {', '.join(arms_data)})")
    for arm_name, arm_over in arm_extra.items():
        if not isinstance(arm_over, dict):
            raise ConfigError(f"override {ARMS_KEY}.{arm_name}: expected {ARMS_KEY}.{arm_name}.section.key=value")
        if "name" in arm_over:
            raise ConfigError(f"override {ARMS_KEY}.{arm_name}.name: an arm's name is its key in {ARMS_KEY}")
    name = extra.pop("name", data.get("name", default_name))
    arms = []
    for arm_name, arm_data in arms_data.items():
        if not _ARM_NAME.match(arm_name) or arm_name in _RESERVED_ARM_NAMES:
            raise ConfigError(
                f"{ARMS_KEY}.{arm_name}: an arm name must be letters, digits, '_' or '-' and not one of "
                f"{list(_RESERVED_ARM_NAMES)}"
            )
        if arm_data is None:
            arm_data = {}
        if not isinstance(arm_data, dict):
            raise ConfigError(f"{ARMS_KEY}.{arm_name}: expected a mapping of sections, got {arm_data!r}")
        merged = merge(merge(merge(data, arm_data), extra), arm_extra.get(arm_name, {}))
        merged["name"] = arm_name
        try:
            cfg = build_section(ExperimentConfig, merged, "")
        except ConfigError as e:
            raise ConfigError(f"{ARMS_KEY}.{arm_name}: {e}") from None
        arms.append((arm_name, cfg))
    generations = {cfg.evolve.generations for _, cfg in arms}
    if len(generations) != 1:
        raise ConfigError(
            f"{ARMS_KEY}: every arm needs the same evolve.generations (they step in lockstep), got "
            + ", ".join(f"{n}={c.evolve.generations}" for n, c in arms)
        )
    return SweepConfig(name=check_name(str(name), "name"), arms=tuple(arms))


def dump_sweep(sweep: SweepConfig) -> str:
    """The resolved sweep: every arm written out in full (loads back to an equal SweepConfig)."""
    arms = {}
    for name, cfg in sweep.arms:
        d = to_dict(cfg)
        d.pop("name")
        arms[name] = d
    return dump_versioned({"name": sweep.name, ARMS_KEY: arms})


def to_dict(cfg) -> dict:
    """Plain-YAML-able dict of a config (tuples become lists)."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v

    return plain(cfg)


def dump_versioned(doc: dict) -> str:
    return yaml.safe_dump({files.VERSION_KEY: files.FORMAT_VERSION, **doc}, sort_keys=False)


def dump(cfg: ExperimentConfig) -> str:
    """The resolved config as YAML, with the format version (loads back to an equal config)."""
    return dump_versioned(to_dict(cfg))
