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
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco import rollout as mj_rollout
from rich.console import Console
from rich.table import Table

from mjx_fable import config as config_lib
from mjx_fable import evolve, files, genome, physics, robot
from mjx_fable import problem as problem_lib
from mjx_fable.bench import common
from mjx_fable.physics import native


OPEN_LOOP_AMPLITUDE = 0.8  # N m, open-loop hip torque amplitude for mjx_step and native (limit 1.56)
OPEN_LOOP_HZ = 1.0  # Hz, roughly the gait frequency of the initial genome (omega = 5 rad/s)
NATIVE_CHUNK_DOUBLES = 2**24  # cap on B x chunk x nstate of the native state buffer (128 MiB)


def _open_loop(t, phase):
    """Open-loop hip torques (..., 4) at times t (...,): a sinusoid per robot with a per-leg phase."""
    legs = np.arange(robot.N_LEGS) * (np.pi / 2)
    return OPEN_LOOP_AMPLITUDE * np.sin(2 * np.pi * OPEN_LOOP_HZ * t[..., None] + phase[..., None] + legs)


def rollout_args(s: common.Setup, batch: int, seed: int) -> tuple:
    """The evaluation's arguments for B = batch individuals, each the initial genome perturbed by
    N(0, sigma_init^2) in the search space (a first CMA-ES generation)."""
    p = s.problem
    k_z, k_eval = jax.random.split(jax.random.key(seed))
    z0 = jnp.asarray(genome.initial_search(p.gspec), jnp.float32)
    # z ~ N(z0, sigma_init^2 I): what CMA-ES's first generation evaluates.
    z = z0 + s.cfg.evolve.sigma_init * jax.random.normal(k_z, (batch, p.gspec.size))
    params = jax.block_until_ready(problem_lib.decode_population(p, z))
    return (p.model, p.variants, params, k_eval)


def prepare_rollout(s: common.Setup, batch: int, seed: int) -> tuple[object, tuple, float, float]:
    """(compiled evaluation, its arguments (`rollout_args`), trace+lower s, compile s)."""
    args = rollout_args(s, batch, seed)
    compiled, t_lower, t_compile = common.compile_timed(s.problem.evaluate, *args)
    return compiled, args, t_lower, t_compile


def bench_rollout(s: common.Setup, batch: int, repeats: int, seed: int) -> dict:
    compiled, args, t_lower, t_compile = prepare_rollout(s, batch, seed)
    t0 = time.perf_counter()
    metrics, _ = jax.block_until_ready(compiled(*args))
    first = time.perf_counter() - t0
    walls = common.timed(lambda: compiled(*args), repeats)
    return rollout_stats(s, batch, t_lower, t_compile, first, walls, metrics)


def rollout_stats(s: common.Setup, batch: int, t_lower: float, t_compile: float, first: float, walls: list[float],
                  metrics) -> dict:
    """The fields of a timed rollout (bench_rollout): compile, first call, median wall and rates, and the
    metrics' sanity counts."""
    wall = common.median(walls)
    n_120 = s.cfg.robot.steps(config_lib.ExperimentConfig().rollout.duration)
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


def bench_mjx_step(s: common.Setup, batch: int, repeats: int, seed: int) -> dict:
    mx = physics.put_model(s.m)
    data0 = s.problem.spec.data0
    rng = np.random.default_rng(seed)
    phase = jnp.asarray(rng.uniform(0, 2 * np.pi, batch), jnp.float32)  # U(0, 2 pi) per robot
    legs = jnp.arange(robot.N_LEGS) * (jnp.pi / 2)
    n = s.physics_steps

    def run(phase):
        def one(ph):
            def step(d, _):
                ctrl = OPEN_LOOP_AMPLITUDE * jnp.sin(2 * jnp.pi * OPEN_LOOP_HZ * d.time + ph + legs)
                return mjx.step(mx, d.replace(ctrl=ctrl.astype(d.ctrl.dtype))), None

            d, _ = jax.lax.scan(step, data0, None, length=n)
            return d.qpos

        return jax.vmap(one)(phase)

    compiled, t_lower, t_compile = common.compile_timed(jax.jit(run), phase)
    t0 = time.perf_counter()
    qpos = jax.block_until_ready(compiled(phase))
    first = time.perf_counter() - t0
    walls = common.timed(lambda: compiled(phase), repeats)
    return {
        "trace_lower_s": t_lower,
        "compile_s": t_compile,
        **common.wall_stats(first, walls, batch, n),
        "finite": bool(np.all(np.isfinite(np.asarray(qpos)))),
    }


def bench_native(s: common.Setup, batch: int, repeats: int, threads: int, seed: int) -> dict:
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
        **common.wall_stats(first, walls, batch, n),
        "finite": bool(np.all(np.isfinite(x))),
    }


def bench_generation(steps: int, population: int, repeats: int, overrides=()) -> dict:
    """One real `evolve.make_generation` call (ask -> decode -> evaluate -> tell), S = 1, V = 1."""
    base = common.base_config(overrides)
    dur = steps * base.robot.control_period
    cfg = dataclasses.replace(
        base,
        rollout=dataclasses.replace(base.rollout, duration=dur),
        evolve=dataclasses.replace(base.evolve, population=population, n_runs=1),
    )
    problem = problem_lib.build_problem(cfg)
    strategy = evolve.make_strategy(cfg.evolve, problem.gspec.size)
    state = evolve.init_state(problem, strategy, jax.random.key(cfg.evolve.seed))
    generation = evolve.make_generation(problem, strategy)
    compiled, t_lower, t_compile = common.compile_timed(generation, state)
    t0 = time.perf_counter()
    state, _ = jax.block_until_ready(compiled(state))
    first = time.perf_counter() - t0
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        state, _ = jax.block_until_ready(compiled(state))
        walls.append(time.perf_counter() - t0)
    wall = common.median(walls)
    n_120 = base.robot.steps(base.rollout.duration)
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


def render_table(doc: dict):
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
            common.fmt_rate(ro.get("physics_steps_per_s")),
            common.fmt_rate(ro.get("control_steps_per_s")),
            common.fmt(ro.get("gen_s_at_120s_extrapolated"), ".1f"),
            common.fmt_rate(ms.get("physics_steps_per_s")),
            common.fmt(ra.get("rollout_overhead"), ".2f") + ("x" if "rollout_overhead" in ra else ""),
            common.fmt_rate(na.get("physics_steps_per_s")),
            common.fmt(ra.get("rollout_vs_native"), ".3g") + ("x" if "rollout_vs_native" in ra else ""),
            common.fmt(ro.get("compile_s"), ".1f"),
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


def print_table(doc: dict, markdown: bool) -> None:
    """Print a throughput document's table (rich, or markdown) and its summary lines."""
    if markdown:
        print(markdown_table(doc))
        return
    console = Console(width=170)  # wide enough for all columns in logs and on narrow terminals
    console.print(render_table(doc))
    for line in _summary_lines(doc):
        console.print(line)


def run(args, batches: list[int], steps: int, repeats: int) -> int:
    """`mjx-fable bench --part throughput` (the default) with validated batches, steps and repeats: see
    the module docstring; args.skip, args.native_threads, args.gen_population, args.seed, args.overrides,
    args.out and args.markdown as in `mjx_fable.bench.main`."""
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
    s = common.make_setup(steps, overrides)
    rc = s.cfg.robot
    doc = {
        "schema": common.SCHEMA,
        "meta": common.metadata(threads),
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
                f"  B={b:<6d} {part:<9s} {common.fmt_rate(r[part]['physics_steps_per_s'])} physics steps/s"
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

    print_table(doc, getattr(args, "markdown", False))
    console.print(f"wrote {out}")
    return 0
