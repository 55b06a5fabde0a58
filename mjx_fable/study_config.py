"""The study's configuration (`mjx-fable reproduce`): both evolutions as a sweep (mjx_fable.config's
SweepConfig, with the arms adapt_after_evo and adapt_in_evo), then the paper's tests after them
(`StudyConfig`: the selection, the base, grid and dynamic tests), at a scale (`paper`, or `quick`: the
same code path in minutes). `load_study` reads and checks it once; `dump_study` writes the resolved
study.yaml a study folder is continued from.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import yaml

from mjx_fable import config as config_lib
from mjx_fable import files
from mjx_fable import robot as robot_lib
from mjx_fable.errors import ConfigError
from mjx_fable.robot import RobotConfig, check_cone_friction
from mjx_fable.rollout import MAX_DURATION

Window = tuple[float, ...]  # (start, end) in s


SELECTIONS = ("repeats", "paper")  # StudyConfig.selection


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """The tests after the evolutions (Massi et al. 2019, Sect. 3). Times in s, noise as a fraction.

    selection: how each run's winners are chosen. "repeats" (the default): the `select_top` best
    individuals of each run of **both** arms, with the cerebellum, each re-evaluated over `select_repeats`
    encoder-noise draws (at least `select_noise` of noise on the evolution's own robots) and horizon,
    ranked fall-aware (fewer falls first, then the mean distance); the best is that run's winner (so no
    winner is one lucky draw, docs/decisions.md "Winners"). "paper": Sect. 3's rule — adapt-in-evo's
    winner is its evolution's best individual as scored, adapt-after-evo's the best of its `select_top`
    individuals with the cerebellum, `select_repeats` evaluations on the evolution's robots as they are. base_*: both winners (with the cerebellum) on the nominal robot
    (damping 0.15, `base_noise`, friction 1). grid_*: `grid_robots` robots drawn from `grid_seed`
    (damping ~ U(grid_damping), noise ~ U(grid_noise)) x `grid_frictions` x `grid_repeats`. dynamic_*:
    one robot under the friction schedule ((t0 = 0, mu0), (t1, mu1), ...). *_window: the distance window.
    trace_every: control steps between trace records of every post-evolution rollout (the figures).
    max_batch: rollouts per jitted call (0: as many as fit in memory, experiments.auto_batch). seed: the
    encoder-noise keys of the tests. shard: split every call's batch over all of `jax.devices()`
    (jax.sharding; a chunk is then max_batch or auto_batch per device). video_runs: the videos stage
    renders the winners of runs 0 .. video_runs-1 (0: none; each run's four videos take minutes on a
    CPU, so a study of many runs renders the first).
    """

    selection: str = "repeats"
    select_top: int = 3
    select_repeats: int = 10
    select_noise: float = 0.02
    base_repeats: int = 10
    base_duration: float = 60.0
    base_window: Window = (30.0, 50.0)
    base_noise: float = 0.0
    grid_robots: int = 15
    grid_seed: int = 0
    grid_damping: Window = robot_lib.PERTURBED_DAMPING
    grid_noise: Window = robot_lib.PERTURBED_NOISE
    grid_frictions: tuple[float, ...] = (0.3, 0.5, 0.95)
    grid_repeats: int = 10
    grid_duration: float = 60.0
    grid_window: Window = (30.0, 50.0)
    dynamic_noise: float = 0.02
    dynamic_damping: float = 0.19
    dynamic_schedule: tuple[tuple[float, ...], ...] = ((0.0, 1.0), (50.0, 0.0), (100.0, 0.5))
    dynamic_repeats: int = 5
    dynamic_duration: float = 120.0
    dynamic_window: Window = (50.0, 120.0)
    trace_every: int = 10
    max_batch: int = 0
    shard: bool = False
    seed: int = 0
    video_runs: int = 1

    def __post_init__(self):
        def bad(key, msg):
            raise ConfigError(f"study.{key}: {msg}")

        for key in ("select_top", "select_repeats", "base_repeats", "grid_robots", "grid_repeats", "dynamic_repeats"):
            if getattr(self, key) < 1:
                bad(key, f"must be >= 1, got {getattr(self, key)}")
        for key in ("trace_every", "max_batch", "seed", "grid_seed", "video_runs"):
            if getattr(self, key) < 0:
                bad(key, f"must be >= 0, got {getattr(self, key)}")
        for prefix in ("base", "grid", "dynamic"):
            duration, window = getattr(self, f"{prefix}_duration"), getattr(self, f"{prefix}_window")
            if not 0 < duration <= MAX_DURATION:
                bad(f"{prefix}_duration", f"must lie in (0, {MAX_DURATION:g}] s (rollout.MAX_DURATION), got {duration}")
            if len(window) != 2 or not 0.0 <= window[0] < window[1] <= duration:
                bad(f"{prefix}_window", f"must be (start, end) with 0 <= start < end <= {prefix}_duration={duration}, got {list(window)}")
        for key, lo, hi in (("grid_damping", 0.0, 10.0), ("grid_noise", 0.0, 1.0)):
            r = getattr(self, key)
            if len(r) != 2 or not lo <= r[0] <= r[1] <= hi:
                bad(key, f"must be (low, high) with {lo} <= low <= high <= {hi}, got {list(r)}")
        if not self.grid_frictions or any(not 0.0 <= mu <= 5.0 for mu in self.grid_frictions):
            bad("grid_frictions", f"needs coefficients in [0, 5], got {list(self.grid_frictions)}")
        if len(set(self.grid_frictions)) != len(self.grid_frictions):
            bad("grid_frictions", f"has a repeated value: {list(self.grid_frictions)}")
        if self.selection not in SELECTIONS:
            bad("selection", f"must be one of {list(SELECTIONS)}, got {self.selection!r}")
        if not 0.0 <= self.select_noise <= 1.0:
            bad("select_noise", f"must lie in [0, 1] (a fraction of the signal), got {self.select_noise}")
        if not 0.0 <= self.base_noise <= 1.0 or not 0.0 <= self.dynamic_noise <= 1.0:
            bad("base_noise / dynamic_noise", "must lie in [0, 1] (a fraction of the signal)")
        if self.dynamic_damping < 0:
            bad("dynamic_damping", f"must be >= 0, got {self.dynamic_damping}")
        sched = self.dynamic_schedule
        if not sched or any(len(seg) != 2 for seg in sched):
            bad("dynamic_schedule", f"must be a list of [time, friction] pairs, got {[list(x) for x in sched]}")
        times = [t for t, _ in sched]
        if times[0] != 0.0 or any(b <= a for a, b in zip(times, times[1:])) or times[-1] >= self.dynamic_duration:
            bad("dynamic_schedule", f"times must start at 0, increase and stay below dynamic_duration, got {times}")
        if any(not 0.0 <= mu <= 5.0 for _, mu in sched):
            bad("dynamic_schedule", f"frictions must lie in [0, 5], got {[mu for _, mu in sched]}")

    def times_to_check(self) -> dict[str, float]:
        """Every time of the study by key (each must be a whole number of control periods)."""
        out = {}
        for prefix in ("base", "grid", "dynamic"):
            out[f"{prefix}_duration"] = getattr(self, f"{prefix}_duration")
            w = getattr(self, f"{prefix}_window")
            out[f"{prefix}_window[0]"], out[f"{prefix}_window[1]"] = w
        for i, (t, _) in enumerate(self.dynamic_schedule):
            out[f"dynamic_schedule[{i}]"] = t
        return out


@dataclasses.dataclass(frozen=True)
class Study:
    """A whole reproduction: the evolutions (a sweep with the arms `adapt_after_evo` and `adapt_in_evo`)
    and the tests after them."""

    sweep: config_lib.SweepConfig
    study: StudyConfig
    scale: str


STUDY_ARMS = ("adapt_after_evo", "adapt_in_evo")
# configs/paper_both.yaml, embedded so that `reproduce` runs from an installed package (a test checks
# that the file and this agree).
PAPER_BOTH = {
    "name": "paper_both",
    "evolve": {"generations": 16, "population": 10, "n_runs": 1, "seed": 0},
    config_lib.ARMS_KEY: {
        "adapt_after_evo": {"rollout": {"controller": "pid"}, "evolve": {"evolve_pid": True}},
        "adapt_in_evo": {"rollout": {"controller": "pid+cerebellum"}, "evolve": {"evolve_pid": False}},
    },
}
# `--scale quick`: the same code path in a few minutes on a 2-core CPU (every number is smaller, times
# keep the paper's proportions: windows and friction switches at the same fractions of the horizon).
QUICK = {
    # Sized so that the quick study's winners stand and walk on the default robot (issue 26): with the
    # authors' actuator half of the first generation's gaits flip within 1-3 s, so 3 generations of 6
    # at 6 s gave a winner that fell in every base rollout; 6 of 8 at 10 s, 3 candidates each, gave two
    # upright winners (about the same wall time on a 2-core CPU: compiling dominates).
    "evolve": {"generations": 6, "population": 8},
    "rollout": {"duration": 10.0},
    "study": {
        "select_top": 3, "select_repeats": 3, "base_repeats": 2, "base_duration": 10.0, "base_window": [5.0, 8.0],
        "grid_robots": 4, "grid_repeats": 2, "grid_duration": 10.0, "grid_window": [5.0, 8.0],
        "dynamic_repeats": 2, "dynamic_duration": 10.0, "dynamic_window": [4.0, 10.0],
        "dynamic_schedule": [[0.0, 1.0], [4.0, 0.0], [8.0, 0.5]], "trace_every": 10,
    },
}
SCALES = ("paper", "quick")


def _as_overrides(data: dict, prefix: str = "") -> list[str]:
    """A nested mapping as `section.key=value` strings."""
    out = []
    for k, v in data.items():
        if isinstance(v, dict):
            out += _as_overrides(v, f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}={json.dumps(v)}")  # JSON is YAML
    return out


def load_study(path: str | Path | None = None, overrides: list[str] = (), scale: str = "paper") -> Study:
    """The study: the embedded paper sweep (or a sweep file with a `study` section) <- the scale's
    preset <- overrides. `study.key=value` sets the tests, everything else the evolutions as in
    load_sweep (`evolve.n_runs=4` for every arm, `arms.NAME.section.key=value` for one).

    The preset applies on top of the file, to every arm (a file's sizes, the arms' own included, give
    way to `--scale quick`'s); only overrides beat it. A resolved study (a study.yaml written by
    `dump_study`, which records its scale) already holds its preset's values and is read as it is; its
    scale must be `scale`."""
    if scale not in SCALES:
        raise ConfigError(f"--scale: must be one of {list(SCALES)}, got {scale!r}")
    if path is None:
        data, source, stem = PAPER_BOTH, "the embedded paper_both sweep", "paper_both"
    else:
        path = Path(path)
        data, source, stem = config_lib.read_yaml(path), f"config file {path}", path.stem
        if config_lib.ARMS_KEY not in data:
            raise ConfigError(f"{source}: is not a study: a study file is a sweep with the arms "
                              f"{' and '.join(STUDY_ARMS)} (an `{config_lib.ARMS_KEY}` section) and optionally a `study` "
                              "section, e.g. configs/paper_both.yaml or configs/reproduce_robust.yaml")
    data = dict(data)
    resolved = data.pop("scale", None)  # written by dump_study
    if resolved is not None and resolved != scale:
        raise ConfigError(f"{source}: is a resolved {resolved}-scale study, not {scale}; use --scale {resolved}, "
                          "or the sweep file it came from")
    layers = [data.pop("study", {}) or {}]
    preset = []
    if scale == "quick" and resolved is None:
        quick = dict(QUICK)
        layers.append(quick.pop("study"))
        preset = _as_overrides(quick)
    extra = config_lib.parse_overrides(list(overrides))
    layers.append(extra.pop("study", {}) or {})
    flat = [o for o in overrides if not o.split("=", 1)[0].strip().startswith("study.")]
    sweep = config_lib.sweep_from_data(data, [*preset, *flat], source, stem)
    names = tuple(n for n, _ in sweep.arms)
    if sorted(names) != sorted(STUDY_ARMS):
        raise ConfigError(f"{source}: a study needs exactly the arms {list(STUDY_ARMS)}, got {list(names)}")
    if sweep.arm("adapt_in_evo").rollout.controller != "pid+cerebellum":
        raise ConfigError(f"{source}: arms.adapt_in_evo.rollout.controller must be pid+cerebellum (it learns in evolution)")
    if sweep.arm("adapt_after_evo").rollout.controller != "pid":
        raise ConfigError(f"{source}: arms.adapt_after_evo.rollout.controller must be pid (the cerebellum comes after)")
    runs = {cfg.evolve.n_runs for _, cfg in sweep.arms}
    if len(runs) != 1:
        raise ConfigError(f"{source}: both arms need the same evolve.n_runs (winners are paired by run), got {sorted(runs)}")
    study = _study_config(layers, sweep.arms[0][1].robot)
    return Study(sweep=sweep, study=study, scale=scale)


def _scaled(value, ratio: float, dt: float):
    """A time (or a list of them, a window) times `ratio`, on whole control periods; as given if not numbers."""
    if isinstance(value, (list, tuple)):
        return [_scaled(v, ratio, dt) for v in value]
    try:
        return round(round(float(value) * ratio / dt) * dt, 9)
    except (TypeError, ValueError):
        return value


def _study_times(layers: list[dict], dt: float) -> dict:
    """The `study` sections `layers` (lowest first: a file's, a preset's, the overrides') merged, with a
    test's window (and the dynamic test's friction schedule) scaled to its duration where the duration
    was set above them: `study.dynamic_duration=6` alone shrinks the window (50, 120) to (2.5, 6.0) and
    the switches at 50 and 100 s to 2.5 and 5 s, the proportions of the paper's test (times rounded to
    whole control periods). A window or schedule set with or after its duration is kept as given."""
    merged: dict = {}
    for layer in layers:
        merged = config_lib.merge(merged, layer)
    defaults = config_lib.to_dict(StudyConfig())

    def last(key):  # the highest layer that sets `key` (-1: none)
        return max((i for i, layer in enumerate(layers) if key in layer), default=-1)

    for prefix in ("base", "grid", "dynamic"):
        dk = f"{prefix}_duration"
        at = last(dk)
        for key in (f"{prefix}_window", *(("dynamic_schedule",) if prefix == "dynamic" else ())):
            k_at = last(key)
            if at < 0 or k_at >= at:
                continue
            # The duration in force where the window was set (the default's when it never was).
            below = next((layer[dk] for layer in reversed(layers[:k_at + 1]) if dk in layer), defaults[dk])
            try:
                ratio = float(merged[dk]) / float(below)
            except (TypeError, ValueError, ZeroDivisionError):
                continue  # (the duration's own check names it)
            value = merged.get(key, defaults[key])
            if key == "dynamic_schedule" and isinstance(value, (list, tuple)):  # (time, friction) pairs: the times
                value = [[_scaled(seg[0], ratio, dt), *seg[1:]] if isinstance(seg, (list, tuple)) and seg else seg
                         for seg in value]
            else:
                value = _scaled(value, ratio, dt)
            merged[key] = value
    return merged


def _study_config(layers: list[dict], robot_cfg: RobotConfig) -> StudyConfig:
    """StudyConfig from `study` sections (`_study_times`), checked against the robot's control period and
    contact cone."""
    dt = robot_cfg.control_period
    study = config_lib.build_section(StudyConfig, _study_times(layers, dt), "study")
    for key, value in study.times_to_check().items():
        if abs(value / dt - round(value / dt)) > 1e-6:
            raise ConfigError(f"study.{key}: must be a whole number of control periods ({dt} s), got {value}")
    for prefix in ("base", "grid", "dynamic"):
        n = round(getattr(study, f"{prefix}_duration") / dt)
        if study.trace_every and n % study.trace_every:
            raise ConfigError(f"study.trace_every: must divide {prefix}_duration's {n} control steps, got {study.trace_every}")
    try:
        check_cone_friction(robot_cfg.cone, study.grid_frictions, "study.grid_frictions")
        check_cone_friction(robot_cfg.cone, [mu for _, mu in study.dynamic_schedule], "study.dynamic_schedule")
    except ValueError as e:
        raise ConfigError(str(e)) from None
    return study


def load_tests(overrides: list[str] = (), scale: str = "paper", robot_cfg: RobotConfig = RobotConfig()) -> StudyConfig:
    """The study's test settings alone (`mjx-fable evaluate --experiment`): the defaults (the paper's
    tests), or `--scale quick`'s, <- `study.key=value` overrides; durations scale their windows as in
    load_study."""
    if scale not in SCALES:
        raise ConfigError(f"--scale: must be one of {list(SCALES)}, got {scale!r}")
    bad = [o for o in overrides if not o.split("=", 1)[0].strip().startswith("study.")]
    if bad:
        raise ConfigError(f"override {bad[0]}: expected study.key=value here")
    extra = config_lib.parse_overrides(list(overrides))
    layers = [dict(QUICK["study"])] if scale == "quick" else []
    return _study_config([*layers, extra.get("study", {}) or {}], robot_cfg)


def study_scale(path: str | Path) -> str:
    """The scale a resolved study file (study.yaml, dump_study) records ("paper" for one without)."""
    return str(config_lib.read_yaml(Path(path)).get("scale", "paper"))


def dump_study(s: Study) -> str:
    """The resolved study as YAML (the sweep written out in full, plus `study` and `scale`)."""
    doc = yaml.safe_load(config_lib.dump_sweep(s.sweep))
    doc.pop(files.VERSION_KEY)
    doc["study"] = config_lib.to_dict(s.study)
    doc["scale"] = s.scale
    return config_lib.dump_versioned(doc)
