"""`mjx-fable bench`: the benchmark parts, one module each, and the command that runs them.

* `throughput` (the default part): the full rollout vs bare `mjx.step` vs native MuJoCo, per batch size;
* `settings`: the physics settings table (foot, torso contact, cone, iterations);
* `warm_start`: a cold and a warm start of the persistent compilation cache, in fresh processes;
* `backends`: `robot.backend=mjx` against native per batch, and one paper generation natively;
* `sweep`: the paper's two-arm sweep at S seeds per arm, per backend, projected to the paper's protocol;
* `crossing`: what a native control step pays beyond the physics (the FFI handler, the callback), per
  batch;
* `controller`: PID + cerebellum against PID alone per control step, per batch, in one process;
* `common`: what they share (schema, machine metadata, timing, the benchmarked setup, number formats).

Every part writes its JSON after every measurement, so a run cut off by a time limit keeps what it
finished; `--part all --out DIR/bench.json` runs every part, each into DIR/bench_<part>.json.
"""

from __future__ import annotations

import copy
from pathlib import Path

from rich.console import Console

from mjx_fable import files, physics, robot
from mjx_fable.bench import backends, common, crossing, settings, sweep, throughput, warm_start
from mjx_fable.bench import controller as controller_part  # (`controller` is also --controller's value below)
from mjx_fable.errors import ConfigError
from mjx_fable.rollout import MAX_DURATION


def main(args) -> int:
    """`mjx-fable bench`: args.batches (comma string), args.steps, args.out, and the optional
    args.repeats, args.skip (comma string of rollout,mjx_step,native,generation), args.native_threads,
    args.gen_population (0 = skip the generation timing), args.seed, args.overrides (section.key=value
    strings applied to the embedded config, e.g. robot.iterations=1); args.show (a saved JSON: print its
    table, run nothing) and args.markdown (print the table as markdown). The output's folder is locked
    (files.folder_lock) while it runs; an output inside a run or study folder is not replaced without
    args.force."""
    if getattr(args, "show", None) is not None:
        return _main(args)
    check_args(args)  # every option before any measurement (a bad one found after a minute of work is lost work)
    out = Path(args.out)
    part = getattr(args, "part", "throughput") or "throughput"
    names = [f"{out.stem}_{name}{out.suffix or '.json'}" for name in ALL_PARTS] if part == "all" else [out.name]
    for name in names:
        files.check_replaceable(out.with_name(name), getattr(args, "force", False))
    with files.folder_lock(out.parent):
        return _main(args)


def check_args(args) -> None:
    """ConfigError naming the first option out of its bounds: --native-threads >= 1, --steps a rollout of at
    most rollout.MAX_DURATION, --horizon in (0, MAX_DURATION], --generations >= 2, --gen-population >= 0,
    --repeats >= 1, --batches positive integers."""
    common.parse_batches(args.batches)
    threads = getattr(args, "native_threads", None)
    if threads is not None and threads < 1:
        raise ConfigError(f"--native-threads: must be >= 1, got {threads}")
    dt = robot.RobotConfig().control_period
    steps = getattr(args, "steps", 1)
    if not 1 <= steps <= MAX_DURATION / dt:
        raise ConfigError(f"--steps: must lie in [1, {int(MAX_DURATION / dt)}] (rollout.MAX_DURATION = {MAX_DURATION:g} s "
                          f"at {dt:g} s per step), got {steps}")
    horizon = getattr(args, "horizon", None)
    if horizon is not None and not 0 < horizon <= MAX_DURATION:  # (NaN fails too)
        raise ConfigError(f"--horizon: must lie in (0, {MAX_DURATION:g}] s (rollout.MAX_DURATION), got {horizon}")
    gens = getattr(args, "generations", None)
    if gens is not None and gens < 2:
        raise ConfigError(f"--generations: must be >= 2 (the first one compiles), got {gens}")
    if getattr(args, "gen_population", 0) < 0:
        raise ConfigError(f"--gen-population: must be >= 0, got {args.gen_population}")
    if getattr(args, "repeats", 1) < 1:
        raise ConfigError(f"--repeats: must be >= 1, got {args.repeats}")


# --part all: every part, in this order (warm-start first: its probes are fresh processes, best started
# before this one holds a GPU).
ALL_PARTS = ("warm-start", "throughput", "settings", "backends", "sweep")


def _main(args) -> int:
    show = getattr(args, "show", None)
    if show is not None:
        doc = files.read_json(Path(show), "bench results", keys=("meta",))
        other = {"settings": settings.settings_markdown, "backends": backends.backends_markdown,
                 "warm-start": warm_start.warm_start_markdown, "sweep": sweep.sweep_markdown,
                 "crossing": crossing.crossing_markdown, "controller": controller_part.controller_markdown}
        if doc.get("part") in other:
            print(other[doc["part"]](doc))
        else:
            throughput.print_table(doc, getattr(args, "markdown", False))
        return 0
    batches = common.parse_batches(args.batches)
    steps = int(args.steps)
    if steps < 1:
        raise ConfigError(f"--steps: must be >= 1, got {steps}")
    repeats = int(getattr(args, "repeats", 3))
    if repeats < 1:
        raise ConfigError(f"--repeats: must be >= 1, got {repeats}")
    part = getattr(args, "part", "throughput") or "throughput"
    if part == "all":
        # Every part, one after the other, each into its own JSON next to --out (bench_<part>.json).
        out = Path(args.out)
        for name in ALL_PARTS:
            sub = copy.copy(args)
            sub.part = name
            sub.out = str(out.with_name(f"{out.stem}_{name}{out.suffix or '.json'}"))
            if name == "settings":
                sub.batches = ",".join(str(b) for b in [max(batches), 1, 10])
            if name == "sweep":  # short unless asked: S = 100 at 12 s takes hours on any machine
                sub.seeds = getattr(args, "seeds", None) or "1,10"
                sub.horizon = getattr(args, "horizon", None) or 2.0
            _main(sub)  # (main holds the folder's lock)
        return 0
    if part != "throughput":
        return _main_other(args, part, batches, steps, repeats)
    return throughput.run(args, batches, steps, repeats)



PARTS = ("throughput", "settings", "warm-start", "backends", "sweep", "crossing", "controller")


def _main_other(args, part: str, batches: list[int], steps: int, repeats: int) -> int:
    """`--part settings | warm-start | backends | sweep | crossing | controller` (their modules)."""
    if part not in PARTS:
        raise ConfigError(f"--part: must be one of {list(PARTS)}, got {part!r}")
    out = Path(args.out)
    files.check_writable(out.parent)
    console = Console(stderr=True)
    overrides = list(getattr(args, "overrides", None) or ())
    seed = int(getattr(args, "seed", 0))
    if part == "settings":
        only = getattr(args, "settings", None)
        idx = None
        if only:
            try:
                idx = [int(x) for x in only.split(",") if x.strip()]
            except ValueError:
                raise ConfigError(f"--settings: expected comma-separated indices, got {only!r}") from None
            bad = [i for i in idx if not 0 <= i < len(settings.SETTINGS)]
            if bad:
                raise ConfigError(f"--settings: indices must lie in [0, {len(settings.SETTINGS)}), got {bad}")
        controller = getattr(args, "controller", None) or "pid+cerebellum"
        doc = settings.run_settings(out, steps, batches[0], batches[1:], repeats, controller, idx, seed, console)
        print(settings.settings_markdown(doc))
    elif part == "warm-start":
        pop = int(getattr(args, "gen_population", 10)) or 10
        doc = warm_start.run_warm_start(out, steps, pop, overrides, console)
        print(warm_start.warm_start_markdown(doc))
    elif part == "sweep":
        seeds = common.parse_batches(getattr(args, "seeds", None) or "1,10,100", "--seeds")
        engines = [b.strip() for b in (getattr(args, "backends", None) or "mjx,native").split(",") if b.strip()]
        bad = [b for b in engines if b not in physics.BACKENDS]
        if bad or not engines:
            raise ConfigError(f"--backends: each must be one of {list(physics.BACKENDS)}, got {engines}")
        horizon = getattr(args, "horizon", None)
        horizon = 12.0 if horizon is None else float(horizon)
        gens = getattr(args, "generations", None)
        gens = 2 if gens is None else int(gens)
        if horizon <= 0 or gens < 2:
            raise ConfigError(f"--horizon must be > 0 and --generations >= 2 (the first one compiles), "
                                         f"got {horizon}, {gens}")
        doc = sweep.run_sweep(out, seeds, horizon, gens, engines, console, overrides)
        print(sweep.sweep_markdown(doc))
    elif part == "crossing":
        doc = crossing.run_crossing(out, steps, batches, repeats, overrides, seed, console)
        print(crossing.crossing_markdown(doc))
    elif part == "controller":
        doc = controller_part.run_controller(out, steps, batches, repeats, overrides, seed, console)
        print(controller_part.controller_markdown(doc))
    else:
        gen = int(getattr(args, "gen_population", 10)) > 1
        doc = backends.run_backends(out, steps, batches, repeats, overrides, seed, console, gen)
        print(backends.backends_markdown(doc))
    console.print(f"wrote {out}")
    return 0

