"""Throughput and latency benchmark: the full rollout vs bare `mjx.step` vs native MuJoCo, per batch size.

For each batch size B, on the current JAX backend, in one process:

* **rollout**: `rollout.make_evaluate` over P = B individuals x V = 1 variant (the nominal robot), each
  individual the initial genome perturbed by N(0, sigma_init^2) in the search space (a first CMA-ES
  generation). Physics steps/s = B * steps * substeps / wall; control steps/s = B * steps / wall.
  Seconds per CMA-ES generation of population B at the paper's 120 s horizon are **extrapolated** from
  the measured wall per control step (wall * n_120s / steps), not measured.
* **mjx_step**: bare `mjx.step` of the same model, vmapped over B data, inside one jitted `lax.scan` of
  the same number of physics steps, open-loop sinusoidal torques. rollout_overhead = rollout wall /
  mjx_step wall (the cost of CPG + encoder noise + PID + streaming metrics + friction schedule).
* **native**: `mujoco.rollout` (float64, C, a thread pool of `native_threads` = `native.default_threads()`),
  B rollouts of the same model from the same keyframe, the same open-loop torques and number of
  physics steps, run in time chunks (the state output is B x chunk x nstate doubles).
  mjx_vs_native = rollout physics steps/s / native physics steps/s.

Every JAX program is lowered and compiled explicitly (trace+lower and compile seconds are reported
separately), run once as a warm-up, then timed `repeats` times with `block_until_ready`; the median is
reported (all samples are in the JSON). Optionally one real `evolve.make_generation` call (ask -> decode
-> evaluate -> tell) is timed for a small population at the bench horizon.

The JSON is rewritten after every measurement, so a run cut off by a time limit keeps what it finished.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import os
import platform
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

# config before evolve: config builds EvolveConfig() at import, which imports evolve's registry.
from mjx_fable import config as config_lib
from mjx_fable import evolve, files, genome, physics, robot, rollout
from mjx_fable.physics import native

SCHEMA = 1
OPEN_LOOP_AMPLITUDE = 0.8  # N m, open-loop hip torque amplitude for mjx_step and native (limit 1.56)
OPEN_LOOP_HZ = 1.0  # Hz, roughly the gait frequency of the initial genome (omega = 5 rad/s)
NATIVE_CHUNK_DOUBLES = 2**24  # cap on B x chunk x nstate of the native state buffer (128 MiB)


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def _wall_stats(first: float, walls: list[float], batch: int, physics_steps: int) -> dict:
    """The timing fields every part reports: first call, median wall, physics throughput."""
    wall = _median(walls)
    return {
        "first_call_s": first,
        "wall_s": wall,
        "wall_samples_s": walls,
        "physics_steps_per_s": batch * physics_steps / wall,
        "us_per_physics_step": 1e6 * wall / physics_steps,
    }


def _timed(fn, repeats: int) -> list[float]:
    """Wall seconds of `repeats` calls of fn(), each blocked until its result is ready."""
    import jax

    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out


def _compile(jitted, *args) -> tuple[object, float, float]:
    """(compiled, trace+lower s, compile s) of a jitted function for these arguments."""
    t0 = time.perf_counter()
    lowered = jitted.lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, t1 - t0, t2 - t1


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "evosax", "numpy"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "?"
    return out


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "?"


def _gpu_name() -> str | None:
    try:
        res = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
            capture_output=True, text=True, timeout=20,
        )
        return (res.stdout.strip() or None) if res.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def metadata(native_threads: int) -> dict:
    import jax

    dev = jax.devices()[0]
    return {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "jax_backend": jax.default_backend(),
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "nvidia_smi": _gpu_name(),
        "cpu_model": _cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "native_threads": native_threads,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": _versions(),
    }


@dataclasses.dataclass(frozen=True)
class Setup:
    """What every batch size shares: the config, the native model and the JAX rollout pieces."""

    cfg: config_lib.ExperimentConfig
    steps: int  # control steps per timed rollout
    problem: evolve.Problem
    m: object  # mujoco.MjModel

    @property
    def substeps(self) -> int:
        return self.cfg.robot.substeps

    @property
    def physics_steps(self) -> int:
        return self.steps * self.substeps


def _base_config(overrides) -> config_lib.ExperimentConfig:
    """The embedded paper config with `section.key=value` overrides (rollout.duration is set by --steps)."""
    return config_lib.load(None, list(overrides or ()))


def make_setup(steps: int, overrides=()) -> Setup:
    base = _base_config(overrides)
    dur = steps * base.robot.control_period
    cfg = dataclasses.replace(base, rollout=dataclasses.replace(base.rollout, duration=dur))
    problem = evolve.build_problem(cfg)
    return Setup(cfg=cfg, steps=steps, problem=problem, m=robot.load_model(cfg.robot))


def _open_loop(t, phase):
    """Open-loop hip torques (..., 4) at times t (...,): a sinusoid per robot with a per-leg phase."""
    legs = np.arange(4) * (np.pi / 2)
    return OPEN_LOOP_AMPLITUDE * np.sin(2 * np.pi * OPEN_LOOP_HZ * t[..., None] + phase[..., None] + legs)


def bench_rollout(s: Setup, batch: int, repeats: int, seed: int) -> dict:
    import jax
    import jax.numpy as jnp

    p = s.problem
    k_z, k_eval = jax.random.split(jax.random.key(seed))
    z0 = jnp.asarray(genome.initial_search(p.gspec), jnp.float32)
    # z ~ N(z0, sigma_init^2 I): what CMA-ES's first generation evaluates.
    z = z0 + s.cfg.evolve.sigma_init * jax.random.normal(k_z, (batch, p.gspec.size))
    params = jax.block_until_ready(evolve.decode_population(p, z))
    args = (p.model, p.variants, params, k_eval)
    compiled, t_lower, t_compile = _compile(p.evaluate, *args)
    t0 = time.perf_counter()
    metrics, _ = jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    walls = _timed(lambda: compiled(*args), repeats)
    wall = _median(walls)
    n_120 = int(round(config_lib.ExperimentConfig().rollout.duration / s.cfg.robot.control_period))
    dist = np.asarray(metrics.distance)
    return {
        "trace_lower_s": t_lower,
        "compile_s": t_compile,
        "first_call_s": first,
        "wall_s": wall,
        "wall_samples_s": walls,
        "physics_steps_per_s": batch * s.physics_steps / wall,
        "control_steps_per_s": batch * s.steps / wall,
        "us_per_control_step": 1e6 * wall / s.steps,
        "us_per_physics_step": 1e6 * wall / s.physics_steps,
        "gen_s_at_120s_extrapolated": wall * n_120 / s.steps,
        "invalid": int(np.sum(np.asarray(metrics.invalid))),
        "fallen": int(np.sum(np.asarray(metrics.fallen))),
        "mean_distance_m": float(np.mean(dist)),
    }


def bench_mjx_step(s: Setup, batch: int, repeats: int, seed: int) -> dict:
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    mx = mjx.put_model(s.m)
    data0 = s.problem.spec.data0
    rng = np.random.default_rng(seed)
    phase = jnp.asarray(rng.uniform(0, 2 * np.pi, batch), jnp.float32)  # U(0, 2 pi) per robot
    legs = jnp.arange(4) * (jnp.pi / 2)
    n = s.physics_steps

    def run(phase):
        def one(ph):
            def step(d, _):
                ctrl = OPEN_LOOP_AMPLITUDE * jnp.sin(2 * jnp.pi * OPEN_LOOP_HZ * d.time + ph + legs)
                return mjx.step(mx, d.replace(ctrl=ctrl.astype(d.ctrl.dtype))), None

            d, _ = jax.lax.scan(step, data0, None, length=n)
            return d.qpos

        return jax.vmap(one)(phase)

    compiled, t_lower, t_compile = _compile(jax.jit(run), phase)
    t0 = time.perf_counter()
    qpos = jax.block_until_ready(compiled(phase))
    first = time.perf_counter() - t0
    walls = _timed(lambda: compiled(phase), repeats)
    return {
        "trace_lower_s": t_lower,
        "compile_s": t_compile,
        **_wall_stats(first, walls, batch, n),
        "finite": bool(np.all(np.isfinite(np.asarray(qpos)))),
    }


def bench_native(s: Setup, batch: int, repeats: int, threads: int, seed: int) -> dict:
    import mujoco
    from mujoco import rollout as mj_rollout

    m = s.m
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    nstate = mujoco.mj_stateSize(m, spec)
    x0 = np.empty(nstate)
    mujoco.mj_getState(m, d, x0, spec)
    n = s.physics_steps
    chunk = int(max(1, min(n, NATIVE_CHUNK_DOUBLES // max(1, batch * nstate))))
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, batch)  # U(0, 2 pi) per robot, as in bench_mjx_step
    dt = m.opt.timestep
    # Controls per chunk start, precomputed so the timed loop is the C rollout alone.
    starts = list(range(0, n, chunk))
    controls = [
        _open_loop(dt * (k + np.arange(min(chunk, n - k)))[None, :], phase[:, None]) for k in starts
    ]
    buffers = {c.shape[1]: np.empty((batch, c.shape[1], nstate)) for c in controls}
    datas = [mujoco.MjData(m) for _ in range(threads)]
    pool = mj_rollout.Rollout(nthread=threads if threads > 1 else 0)

    def run():
        x = np.tile(x0, (batch, 1))
        for ctrl in controls:
            out = buffers[ctrl.shape[1]]
            pool.rollout(m, datas, x, ctrl, nstep=ctrl.shape[1], state=out)
            x = out[:, -1, :]
        return x

    try:
        t0 = time.perf_counter()
        x = run()  # warm-up (thread start, page faults of the buffers)
        first = time.perf_counter() - t0
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            x = run()
            walls.append(time.perf_counter() - t0)
    finally:
        pool.close()
    return {
        "threads": threads,
        "chunk_steps": chunk,
        **_wall_stats(first, walls, batch, n),
        "finite": bool(np.all(np.isfinite(x))),
    }


def bench_generation(steps: int, population: int, repeats: int, overrides=()) -> dict:
    """One real `evolve.make_generation` call (ask -> decode -> evaluate -> tell), S = 1, V = 1."""
    import jax

    base = _base_config(overrides)
    dur = steps * base.robot.control_period
    cfg = dataclasses.replace(
        base,
        rollout=dataclasses.replace(base.rollout, duration=dur),
        evolve=dataclasses.replace(base.evolve, population=population, n_runs=1),
    )
    problem = evolve.build_problem(cfg)
    strategy = evolve.make_strategy(cfg.evolve, problem.gspec.size)
    state = evolve.init_state(problem, strategy, jax.random.key(cfg.evolve.seed))
    generation = evolve.make_generation(problem, strategy)
    compiled, t_lower, t_compile = _compile(generation, state)
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(compiled(state))
    first = time.perf_counter() - t0
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(compiled(state))
        walls.append(time.perf_counter() - t0)
    wall = _median(walls)
    n_120 = int(round(base.rollout.duration / base.robot.control_period))
    return {
        "population": population,
        "steps": steps,
        "trace_lower_s": t_lower,
        "compile_s": t_compile,
        "first_call_s": first,
        "wall_s": wall,
        "wall_samples_s": walls,
        "gen_s_at_120s_extrapolated": wall * n_120 / steps,
    }


def _ratios(r: dict) -> dict:
    out = {}
    if "rollout" in r and "mjx_step" in r:
        out["rollout_overhead"] = r["rollout"]["wall_s"] / r["mjx_step"]["wall_s"]
    if "rollout" in r and "native" in r:
        out["rollout_vs_native"] = r["rollout"]["physics_steps_per_s"] / r["native"]["physics_steps_per_s"]
    if "mjx_step" in r and "native" in r:
        out["mjx_step_vs_native"] = r["mjx_step"]["physics_steps_per_s"] / r["native"]["physics_steps_per_s"]
    return out


def _fmt_rate(x: float | None) -> str:
    if x is None:
        return "-"
    if x >= 1e6:
        return f"{x / 1e6:.2f} M"
    if x >= 1e3:
        return f"{x / 1e3:.1f} k"
    return f"{x:.0f}"


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def render_table(doc: dict):
    from rich.table import Table

    meta, c = doc["meta"], doc["config"]
    title = (
        f"mjx-fable bench: {meta['jax_backend']} ({meta['device_kind']}), {c['steps']} control steps x "
        f"{c['substeps']} substeps of {c['timestep'] * 1e3:g} ms, {c.get('solver', '?')}/{c.get('cone', '?')} "
        f"{c.get('iterations', '?')} it., V = 1, native {meta['native_threads']} threads"
    )
    t = Table(title=title)
    cols, rows = _rows(doc)
    for col in cols:
        t.add_column(col, justify="right")
    for row in rows:
        t.add_row(*row)
    return t


def _rows(doc: dict) -> tuple[tuple[str, ...], list[tuple[str, ...]]]:
    cols = (
        "B", "rollout phys steps/s", "ctrl steps/s", "s/gen @120 s (extrap.)", "bare mjx.step steps/s",
        "rollout overhead", "native steps/s", "rollout / native", "compile s",
    )
    rows = []
    for r in doc["results"]:
        ro, ms, na, ra = r.get("rollout", {}), r.get("mjx_step", {}), r.get("native", {}), r.get("ratios", {})
        rows.append((
            str(r["batch"]),
            _fmt_rate(ro.get("physics_steps_per_s")),
            _fmt_rate(ro.get("control_steps_per_s")),
            _fmt(ro.get("gen_s_at_120s_extrapolated"), ".1f"),
            _fmt_rate(ms.get("physics_steps_per_s")),
            _fmt(ra.get("rollout_overhead"), ".2f") + ("x" if "rollout_overhead" in ra else ""),
            _fmt_rate(na.get("physics_steps_per_s")),
            _fmt(ra.get("rollout_vs_native"), ".3g") + ("x" if "rollout_vs_native" in ra else ""),
            _fmt(ro.get("compile_s"), ".1f"),
        ))
    return cols, rows


def markdown_table(doc: dict) -> str:
    """The result table as GitHub markdown (for BENCHMARKS.md)."""
    cols, rows = _rows(doc)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---:|" * len(cols)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines + [""] + [f"- {line}" for line in _summary_lines(doc)])


def _summary_lines(doc: dict) -> list[str]:
    lines = []
    lat = doc.get("latency_b1")
    if lat:
        parts = [f"{k} {v:.1f} us" for k, v in lat.items() if k.startswith("us_")]
        lines.append("B = 1 latency: " + ", ".join(parts))
    g = doc.get("generation")
    if g:
        lines.append(
            f"evolve.make_generation, population {g['population']}, {g['steps']} control steps: "
            f"{g['wall_s']:.3f} s measured (compile {g['compile_s']:.1f} s); "
            f"{g['gen_s_at_120s_extrapolated']:.1f} s/gen at 120 s (extrapolated)"
        )
    return lines


def _parse_batches(text: str, flag: str = "--batches") -> list[int]:
    try:
        batches = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise config_lib.ConfigError(f"{flag}: expected comma-separated integers, got {text!r}") from None
    if not batches or any(b < 1 for b in batches):
        raise config_lib.ConfigError(f"{flag}: need positive integers, got {text!r}")
    return batches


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
    out = Path(args.out)
    part = getattr(args, "part", "throughput") or "throughput"
    names = [f"{out.stem}_{name}{out.suffix or '.json'}" for name in ALL_PARTS] if part == "all" else [out.name]
    for name in names:
        files.check_replaceable(out.with_name(name), getattr(args, "force", False))
    with files.folder_lock(out.parent):
        return _main(args)


# --part all: every part, in this order (warm-start first: its probes are fresh processes, best started
# before this one holds a GPU).
ALL_PARTS = ("warm-start", "throughput", "settings", "backends", "sweep")


def _main(args) -> int:
    from rich.console import Console

    show = getattr(args, "show", None)
    if show is not None:
        doc = files.read_json(Path(show), "bench results", keys=("meta",))
        from mjx_fable import bench_settings

        other = {"settings": bench_settings.settings_markdown, "backends": bench_settings.backends_markdown,
                 "warm-start": bench_settings.warm_start_markdown, "sweep": bench_settings.sweep_markdown}
        if doc.get("part") in other:
            print(other[doc["part"]](doc))
        else:
            _print(doc, getattr(args, "markdown", False))
        return 0
    batches = _parse_batches(args.batches)
    steps = int(args.steps)
    if steps < 1:
        raise config_lib.ConfigError(f"--steps: must be >= 1, got {steps}")
    repeats = int(getattr(args, "repeats", 3))
    if repeats < 1:
        raise config_lib.ConfigError(f"--repeats: must be >= 1, got {repeats}")
    part = getattr(args, "part", "throughput") or "throughput"
    if part == "all":
        # Every part, one after the other, each into its own JSON next to --out (bench_<part>.json).
        import copy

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
    skip = {x.strip() for x in (getattr(args, "skip", "") or "").split(",") if x.strip()}
    unknown = skip - {"rollout", "mjx_step", "native", "generation"}
    if unknown:
        raise config_lib.ConfigError(f"--skip: unknown part(s) {sorted(unknown)}")
    threads = int(getattr(args, "native_threads", None) or native.default_threads())
    gen_pop = int(getattr(args, "gen_population", 10))
    seed = int(getattr(args, "seed", 0))
    out = Path(args.out)
    files.check_writable(out.parent)  # before compiling
    console = Console(stderr=True)

    # The rollout is MJX's unless an override names another backend: this part compares it with bare
    # mjx.step and with native MuJoCo open loop (--part backends compares the two backends).
    overrides = ["robot.backend=mjx", *(getattr(args, "overrides", None) or ())]
    s = make_setup(steps, overrides)
    rc = s.cfg.robot
    doc = {
        "schema": SCHEMA,
        "meta": metadata(threads),
        "config": {
            "batches": batches,
            "steps": steps,
            "horizon_s": steps * rc.control_period,
            "substeps": rc.substeps,
            "physics_steps": s.physics_steps,
            "timestep": rc.timestep,
            "control_period": rc.control_period,
            "solver": rc.solver,
            "cone": rc.cone,
            "iterations": rc.iterations,
            "ls_iterations": rc.ls_iterations,
            "backend": rc.backend,
            "robot": config_lib.to_dict(rc),
            "overrides": overrides,
            "variants": 1,
            "sigma_init": s.cfg.evolve.sigma_init,
            "paper_horizon_s": config_lib.ExperimentConfig().rollout.duration,
            "repeats": repeats,
            "skip": sorted(skip),
            "open_loop": {"amplitude_Nm": OPEN_LOOP_AMPLITUDE, "hz": OPEN_LOOP_HZ},
        },
        "results": [],
        "generation": None,
        "latency_b1": None,
    }

    def save():
        files.write_json(out, doc)

    m = doc["meta"]
    console.print(
        f"[bold]mjx-fable bench[/] on {m['jax_backend']} ({m['device_kind']}), {m['cpu_count']} CPUs; "
        f"batches {batches}, {steps} control steps ({s.physics_steps} physics steps), repeats {repeats}"
    )
    for b in batches:
        r = {"batch": b}
        doc["results"].append(r)
        for part in ("rollout", "mjx_step", "native"):
            if part in skip:
                continue
            t0 = time.perf_counter()
            if part == "rollout":
                r[part] = bench_rollout(s, b, repeats, seed)
            elif part == "mjx_step":
                r[part] = bench_mjx_step(s, b, repeats, seed)
            else:
                r[part] = bench_native(s, b, repeats, threads, seed)
            r["ratios"] = _ratios(r)
            save()
            console.print(
                f"  B={b:<6d} {part:<9s} {_fmt_rate(r[part]['physics_steps_per_s'])} physics steps/s"
                f"  (median {r[part]['wall_s']:.3f} s; part took {time.perf_counter() - t0:.1f} s)"
            )
        if b == 1:
            lat = {}
            if "rollout" in r:
                lat["us_per_control_step_rollout"] = r["rollout"]["us_per_control_step"]
                lat["us_per_physics_step_rollout"] = r["rollout"]["us_per_physics_step"]
                lat["rollout_compile_s"] = r["rollout"]["compile_s"]
            if "mjx_step" in r:
                lat["us_per_physics_step_mjx_step"] = r["mjx_step"]["us_per_physics_step"]
                lat["mjx_step_compile_s"] = r["mjx_step"]["compile_s"]
            if "native" in r:
                lat["us_per_physics_step_native"] = r["native"]["us_per_physics_step"]
            doc["latency_b1"] = lat
            save()
    if gen_pop > 1 and "generation" not in skip:
        t0 = time.perf_counter()
        doc["generation"] = bench_generation(steps, gen_pop, repeats, overrides)
        save()
        console.print(f"  generation (population {gen_pop}) took {time.perf_counter() - t0:.1f} s")

    _print(doc, getattr(args, "markdown", False))
    console.print(f"wrote {out}")
    return 0


PARTS = ("throughput", "settings", "warm-start", "backends", "sweep")


def _main_other(args, part: str, batches: list[int], steps: int, repeats: int) -> int:
    """`--part settings | warm-start | backends` (mjx_fable.bench_settings)."""
    from rich.console import Console

    from mjx_fable import bench_settings

    if part not in PARTS:
        raise config_lib.ConfigError(f"--part: must be one of {list(PARTS)}, got {part!r}")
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
                raise config_lib.ConfigError(f"--settings: expected comma-separated indices, got {only!r}") from None
            bad = [i for i in idx if not 0 <= i < len(bench_settings.SETTINGS)]
            if bad:
                raise config_lib.ConfigError(f"--settings: indices must lie in [0, {len(bench_settings.SETTINGS)}), got {bad}")
        controller = getattr(args, "controller", None) or "pid+cerebellum"
        doc = bench_settings.run_settings(out, steps, batches[0], batches[1:], repeats, controller, idx, seed, console)
        print(bench_settings.settings_markdown(doc))
    elif part == "warm-start":
        pop = int(getattr(args, "gen_population", 10)) or 10
        doc = bench_settings.run_warm_start(out, steps, pop, overrides, console)
        print(bench_settings.warm_start_markdown(doc))
    elif part == "sweep":
        seeds = _parse_batches(getattr(args, "seeds", None) or "1,10,100", "--seeds")
        backends = [b.strip() for b in (getattr(args, "backends", None) or "mjx,native").split(",") if b.strip()]
        bad = [b for b in backends if b not in physics.BACKENDS]
        if bad or not backends:
            raise config_lib.ConfigError(f"--backends: each must be one of {list(physics.BACKENDS)}, got {backends}")
        horizon = getattr(args, "horizon", None)
        horizon = 12.0 if horizon is None else float(horizon)
        gens = getattr(args, "generations", None)
        gens = 2 if gens is None else int(gens)
        if horizon <= 0 or gens < 2:
            raise config_lib.ConfigError(f"--horizon must be > 0 and --generations >= 2 (the first one compiles), "
                                         f"got {horizon}, {gens}")
        doc = bench_settings.run_sweep(out, seeds, horizon, gens, backends, console, overrides)
        print(bench_settings.sweep_markdown(doc))
    else:
        gen = int(getattr(args, "gen_population", 10)) > 1
        doc = bench_settings.run_backends(out, steps, batches, repeats, overrides, seed, console, gen)
        print(bench_settings.backends_markdown(doc))
    console.print(f"wrote {out}")
    return 0


def _print(doc: dict, markdown: bool) -> None:
    from rich.console import Console

    if markdown:
        print(markdown_table(doc))
        return
    console = Console(width=170)  # wide enough for all columns in logs and on narrow terminals
    console.print(render_table(doc))
    for line in _summary_lines(doc):
        console.print(line)
