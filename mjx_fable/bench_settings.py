"""Three more parts of `mjx-fable bench`: the physics settings table, the backends and warm starts.

**settings** (`mjx-fable bench --part settings`): for each combination in `SETTINGS` (foot shape, torso
contact, friction cone, solver and line-search iterations), in one process:

* the full rollout (`rollout.controller`, by default pid+cerebellum) at the throughput batch B (16384 on
  a GPU), and bare `mjx.step` at the same batch and settings (bench.bench_mjx_step): physics steps/s and
  rollout / bare, the share of the physics the controller leaves;
* the rollout's latency at B = 1 and 10 (ms per control step);
* the contacts and constraint rows native MuJoCo builds for that model after 0.4 s standing (what the
  solver has to work through per step).

**backends** (`mjx-fable bench --part backends`): `robot.backend=mjx` against `native` per batch, the same
rollout in the same process, and one real generation of the paper (population 10 x 120 s) on native.

**warm-start** (`mjx-fable bench --part warm-start`): two fresh Python processes, one after the other,
build the same `evolve.make_generation` program with JAX's persistent cache pointed at one empty
folder; the first compiles (cold), the second finds the executable on disk (warm). Each reports
tracing+lowering and compile seconds separately: the cache saves XLA's compile, not Python's trace.

All three write their JSON after every measurement, so a run cut off by a time limit keeps what it finished.
`mjx-fable bench --part all --out DIR/bench.json` runs every part, each into DIR/bench_<part>.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mjx_fable import bench, files
from mjx_fable.physics import native

# name -> robot overrides. The first is today's default; the rest change one or two things at a time.
SETTINGS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("box elliptic 8/8", ()),
    ("box elliptic 4/4", ("robot.iterations=4", "robot.ls_iterations=4")),
    ("box pyramidal 4/8", ("robot.cone=pyramidal", "robot.iterations=4")),
    ("sphere elliptic 8/8", ("robot.foot=sphere",)),
    ("sphere elliptic 4/4", ("robot.foot=sphere", "robot.iterations=4", "robot.ls_iterations=4")),
    ("sphere elliptic 2/4", ("robot.foot=sphere", "robot.iterations=2", "robot.ls_iterations=4")),
    ("sphere elliptic 4/4 no torso", ("robot.foot=sphere", "robot.iterations=4", "robot.ls_iterations=4",
                                      "robot.torso_contact=false")),
    ("sphere pyramidal 4/8", ("robot.foot=sphere", "robot.cone=pyramidal", "robot.iterations=4")),
)


def constraint_counts(m) -> dict:
    """Contacts and constraint rows of native MuJoCo after 0.4 s standing from the keyframe."""
    import mujoco

    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    for _ in range(int(round(0.4 / m.opt.timestep))):
        mujoco.mj_step(m, d)
    return {"contacts": int(d.ncon), "constraint_rows": int(d.nefc)}


def run_settings(out: Path, steps: int, batch: int, latency_batches: list[int], repeats: int,
                 controller: str, only: list[int] | None, seed: int, console) -> dict:
    chosen = [(i, s) for i, s in enumerate(SETTINGS) if only is None or i in only]
    doc = {
        "schema": bench.SCHEMA,
        "part": "settings",
        "meta": bench.metadata(0),
        "config": {"steps": steps, "batch": batch, "latency_batches": latency_batches, "repeats": repeats,
                   "controller": controller},
        "results": [],
    }
    for i, (name, overrides) in chosen:
        t0 = time.perf_counter()
        s = bench.make_setup(steps, ["robot.backend=mjx", *overrides, f"rollout.controller={controller}"])
        rc = s.cfg.robot
        r = {"index": i, "name": name, "overrides": list(overrides), "foot": rc.foot,
             "torso_contact": rc.torso_contact, "cone": rc.cone, "iterations": rc.iterations,
             "ls_iterations": rc.ls_iterations, "physics_steps": s.physics_steps,
             **constraint_counts(s.m)}
        doc["results"].append(r)
        r["rollout"] = bench.bench_rollout(s, batch, repeats, seed)
        files.write_json(out, doc)
        r["mjx_step"] = bench.bench_mjx_step(s, batch, repeats, seed)
        r["rollout_vs_bare"] = r["mjx_step"]["wall_s"] / r["rollout"]["wall_s"]
        files.write_json(out, doc)
        r["latency"] = {}
        for b in latency_batches:
            lat = bench.bench_rollout(s, b, repeats, seed)
            r["latency"][str(b)] = {"ms_per_control_step": lat["us_per_control_step"] / 1e3,
                                    "compile_s": lat["compile_s"], "invalid": lat["invalid"]}
            files.write_json(out, doc)
        console.print(
            f"  {name:<30s} {bench._fmt_rate(r['rollout']['physics_steps_per_s'])} phys steps/s at B={batch}, "
            f"{100 * r['rollout_vs_bare']:.0f} % of bare mjx.step, rows {r['constraint_rows']}"
            f"  ({time.perf_counter() - t0:.0f} s)"
        )
    return doc


def settings_markdown(doc: dict) -> str:
    b = doc["config"]["batch"]
    lats = doc["config"]["latency_batches"]
    cols = ["setting", "contacts / rows", f"rollout phys steps/s, B={b}", "bare mjx.step", "rollout / bare",
            *[f"ms / ctrl step, B={x}" for x in lats], "invalid"]
    lines = ["| " + " | ".join(cols) + " |", "|---|" + "---:|" * (len(cols) - 1)]
    for r in doc["results"]:
        ro, ms = r.get("rollout", {}), r.get("mjx_step", {})
        lat = r.get("latency", {})
        lines.append("| " + " | ".join([
            r["name"], f"{r['contacts']} / {r['constraint_rows']}",
            bench._fmt_rate(ro.get("physics_steps_per_s")), bench._fmt_rate(ms.get("physics_steps_per_s")),
            bench._fmt(r.get("rollout_vs_bare"), ".2f"),
            *[bench._fmt(lat.get(str(x), {}).get("ms_per_control_step"), ".2f") for x in lats],
            str(ro.get("invalid", "-")),
        ]) + " |")
    return "\n".join(lines)


_PROBE = """
import json, sys, time
from mjx_fable import cache
cache.enable(sys.argv[1])
t0 = time.perf_counter()
from mjx_fable import bench
t1 = time.perf_counter()
r = bench.bench_generation(int(sys.argv[2]), int(sys.argv[3]), 1, sys.argv[4:])
r["import_s"] = t1 - t0
r["meta"] = bench.metadata(0)
print("PROBE " + json.dumps(r))
"""


def run_warm_start(out: Path, steps: int, population: int, overrides: list[str], console) -> dict:
    # The machine's metadata comes from the probes: this process must not start JAX on a GPU, whose
    # preallocated memory would leave the probes none (seen on an H100: cuSolver could not start).
    doc = {"schema": bench.SCHEMA, "part": "warm-start", "meta": None,
           "config": {"steps": steps, "population": population, "overrides": overrides}, "runs": []}
    env = {**os.environ, "MJX_FABLE_NO_CACHE": "", "XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    with tempfile.TemporaryDirectory(prefix="mjx_fable_cache_") as folder:
        for label in ("cold", "warm"):
            t0 = time.perf_counter()
            res = subprocess.run([sys.executable, "-c", _PROBE, folder, str(steps), str(population), *overrides],
                                 capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t0
            line = next((x for x in res.stdout.splitlines() if x.startswith("PROBE ")), None)
            if res.returncode != 0 or line is None:
                raise RuntimeError(f"warm-start probe ({label}) failed:\n{res.stderr[-2000:]}")
            r = json.loads(line[len("PROBE "):])
            doc["meta"] = doc["meta"] or r.pop("meta")
            r.pop("meta", None)
            r.update(label=label, process_wall_s=wall,
                     cache_files=sum(1 for _ in Path(folder).rglob("*") if _.is_file()))
            doc["runs"].append(r)
            files.write_json(out, doc)
            console.print(f"  {label}: trace+lower {r['trace_lower_s']:.1f} s, compile {r['compile_s']:.2f} s, "
                          f"process {wall:.1f} s")
    return doc


def warm_start_markdown(doc: dict) -> str:
    lines = ["| run | import s | trace + lower s | compile s | first call s | process wall s |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in doc["runs"]:
        lines.append(f"| {r['label']} | {r['import_s']:.1f} | {r['trace_lower_s']:.1f} | {r['compile_s']:.2f} | "
                     f"{r['first_call_s']:.2f} | {r['process_wall_s']:.1f} |")
    return "\n".join(lines)


def run_backends(out: Path, steps: int, batches: list[int], repeats: int, overrides: list[str], seed: int,
                 console, paper_generation: bool = True) -> dict:
    """robot.backend=mjx against native per batch (same rollout, same process, same JAX device), and one
    real generation of the paper's protocol (population 10 x 120 s) on the native backend."""
    doc = {"schema": bench.SCHEMA, "part": "backends", "meta": bench.metadata(0),
           "config": {"steps": steps, "batches": batches, "repeats": repeats, "overrides": overrides,
                      "native_threads": native.default_threads()},
           "results": [], "paper_generation": None}
    setups = {b: bench.make_setup(steps, overrides + [f"robot.backend={b}"]) for b in ("mjx", "native")}
    for batch in batches:
        r = {"batch": batch}
        doc["results"].append(r)
        for backend, s in setups.items():
            t0 = time.perf_counter()
            r[backend] = bench.bench_rollout(s, batch, repeats, seed)
            files.write_json(out, doc)
            console.print(f"  B={batch:<6d} {backend:<7s} {r[backend]['us_per_control_step'] / 1e3:.3f} ms per control "
                          f"step, compile {r[backend]['compile_s']:.1f} s  ({time.perf_counter() - t0:.0f} s)")
        r["native_speedup"] = r["mjx"]["wall_s"] / r["native"]["wall_s"]
        files.write_json(out, doc)
    if paper_generation:
        from mjx_fable import config as config_lib

        n = int(round(config_lib.ExperimentConfig().rollout.duration / setups["native"].cfg.robot.control_period))
        t0 = time.perf_counter()
        doc["paper_generation"] = bench.bench_generation(n, 10, repeats, overrides + ["robot.backend=native"])
        files.write_json(out, doc)
        console.print(f"  paper generation (10 x 120 s, native): {doc['paper_generation']['wall_s']:.2f} s "
                      f"({time.perf_counter() - t0:.0f} s)")
    return doc


def _ms(part: dict) -> float | None:
    """ms per control step of a timed part, or None if it was not measured."""
    us = part.get("us_per_control_step")
    return None if us is None else us / 1e3


def backends_markdown(doc: dict) -> str:
    lines = ["| B | mjx ms / ctrl step | native ms / ctrl step | native speed-up | mjx compile s | native compile s |",
             "|---:|---:|---:|---:|---:|---:|"]
    for r in doc["results"]:
        mj, na = r.get("mjx", {}), r.get("native", {})
        lines.append("| " + " | ".join([
            str(r["batch"]),
            bench._fmt(_ms(mj), ".3f"),
            bench._fmt(_ms(na), ".3f"),
            bench._fmt(r.get("native_speedup"), ".1f") + ("x" if "native_speedup" in r else ""),
            bench._fmt(mj.get("compile_s"), ".1f"), bench._fmt(na.get("compile_s"), ".1f"),
        ]) + " |")
    g = doc.get("paper_generation")
    if g:
        lines += ["", f"One paper generation (population 10 x 120 s, native): {g['wall_s']:.2f} s measured "
                      f"(compile {g['compile_s']:.1f} s)."]
    return "\n".join(lines)


def run_sweep(out: Path, seeds: list[int], horizon_s: float, generations: int, backends: list[str],
              console, overrides: list[str] = ()) -> dict:
    """The paper's two evolutions as one sweep (`evolve.run_sweep`, the embedded paper_both) at S seeds
    per arm, for each S and physics backend: `generations` real generations at `horizon_s` seconds
    per evaluation, timed one by one. The first generation's extra time over the second is its
    compile; the projection to the paper's protocol (16 generations x 120 s) is that compile plus 16
    times the second generation's wall scaled by 120 / horizon_s (a rollout's cost is linear in its
    control steps: the scan does the same work every step). `auto` is what `physics.choose` picks
    for that batch on this machine. `overrides` (section.key=value) apply to every arm, under the
    timing's own."""
    from mjx_fable import config as config_lib
    from mjx_fable import evolve, physics

    paper = config_lib.sweep_from_data(config_lib.PAPER_BOTH, [], "the embedded paper_both sweep", "paper_both")
    paper_h = paper.arms[0][1].rollout.duration
    paper_g = paper.arms[0][1].evolve.generations
    doc = {"schema": bench.SCHEMA, "part": "sweep", "meta": bench.metadata(native.default_threads()),
           "config": {"seeds": seeds, "horizon_s": horizon_s, "generations": generations, "backends": backends,
                      "paper_horizon_s": paper_h, "paper_generations": paper_g,
                      "native_max_batch": physics.native_max_batch(), "overrides": list(overrides)},
           "results": []}
    for s in seeds:
        for backend in backends:
            timing = [f"evolve.n_runs={s}", f"evolve.generations={generations}",
                      f"rollout.duration={horizon_s}", f"robot.backend={backend}"]
            sweep = config_lib.sweep_from_data(config_lib.PAPER_BOTH, [*overrides, *timing],
                                               "the embedded paper_both sweep", "paper_both")
            batch = sum(evolve.generation_batch(cfg) for _, cfg in sweep.arms)
            r = {"seeds_per_arm": s, "backend": backend, "batch": batch,
                 "auto_picks": physics.choose("auto", batch), "generation_wall_s": []}
            doc["results"].append(r)
            t0 = time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:
                def progress(done, total, rows, r=r):
                    r["generation_wall_s"].append(next(iter(rows.values()))["wall_s"])
                    files.write_json(out, doc)

                evolve.run_sweep(sweep, Path(tmp) / "sweep", progress=progress)
            w = r["generation_wall_s"]
            r["process_wall_s"] = time.perf_counter() - t0
            steady = w[-1]
            r["compile_s_est"] = max(0.0, w[0] - steady) if len(w) > 1 else None
            r["gen_s_at_paper_horizon"] = steady * paper_h / horizon_s
            r["paper_sweep_s_projected"] = (r["compile_s_est"] or 0.0) + paper_g * r["gen_s_at_paper_horizon"]
            r["physics_steps_per_s"] = batch * round(horizon_s / sweep.arms[0][1].robot.timestep) / steady
            files.write_json(out, doc)
            console.print(f"  S={s:<4d} B={batch:<6d} {backend:<7s} generations {', '.join(f'{x:.2f}' for x in w)} s; "
                          f"paper sweep projected {r['paper_sweep_s_projected']:.0f} s")
    return doc


def sweep_markdown(doc: dict) -> str:
    c = doc["config"]
    over = f", overrides {' '.join(c['overrides'])}" if c.get("overrides") else ""
    lines = [f"Paper sweep (2 arms x S seeds per arm{over}), {c['generations']} generations at {c['horizon_s']} s "
             f"timed; projected to {c['paper_generations']} generations x {c['paper_horizon_s']} s.", "",
             "| S per arm | B | backend | auto picks | gen s (timed) | compile s (est.) | gen s at 120 s | "
             "paper sweep s (projected) | physics steps/s |",
             "|---:|---:|---|---|---:|---:|---:|---:|---:|"]
    for r in doc["results"]:
        w = r.get("generation_wall_s") or []
        lines.append("| " + " | ".join([
            str(r["seeds_per_arm"]), str(r["batch"]), r["backend"], r["auto_picks"],
            bench._fmt(w[-1] if w else None, ".2f"), bench._fmt(r.get("compile_s_est"), ".1f"),
            bench._fmt(r.get("gen_s_at_paper_horizon"), ".1f"), bench._fmt(r.get("paper_sweep_s_projected"), ".0f"),
            bench._fmt_rate(r.get("physics_steps_per_s")),
        ]) + " |")
    return "\n".join(lines)
