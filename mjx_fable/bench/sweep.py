"""`mjx-fable bench --part sweep`: the paper's two evolutions as one sweep at S seeds per arm, per
physics backend, timed generation by generation and projected to the paper's protocol. On an engine
of the JAX device (MJX), where the arms share one scan (`evolve.one_scan_problem`), the sweep's
generation is timed both ways in the same run, every arm in one scan and one scan per arm (the path
before), called in turn, with their ratio per control step."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import jax

from mjx_fable import config as config_lib

from mjx_fable import study_config
from mjx_fable import evolve, files, physics
from mjx_fable import problem as problem_lib
from mjx_fable.bench import common
from mjx_fable.physics import native


def run_sweep(out: Path, seeds: list[int], horizon_s: float, generations: int, backends: list[str],
              console, overrides: list[str] = ()) -> dict:
    """The paper's two evolutions as one sweep (the embedded paper_both) at S seeds per arm, for each S
    and physics backend: `generations` generations at `horizon_s` seconds per evaluation, timed one
    by one. The first generation's extra time over the median of the others is its compile; the
    projection to the paper's protocol (16 generations x 120 s) is that compile plus 16 times that
    median scaled by 120 / horizon_s (a rollout's cost is linear in its control steps: the scan does
    the same work every step). `auto` is what `physics.choose` picks for that batch on this machine.
    `overrides` (section.key=value) apply to every arm, under the timing's own.

    On an engine of the host (native) the real `evolve.run_sweep` is timed (checkpoints and logs
    included; each arm has its own scan): one row, "scan": "per arm". On an engine of the JAX device
    (MJX) the generation program `run_sweep` runs (`evolve.sweep_program`) is timed with the arms in
    one scan and with one scan per arm, the two called in turn on the same states so that both meet the
    same machine load: rows "scan": "one" and "per arm", the first carrying `per_arm_over_one_scan`,
    the per-arm time per control step over the one-scan time."""
    paper = config_lib.sweep_from_data(study_config.PAPER_BOTH, [], "the embedded paper_both sweep", "paper_both")
    paper_h = paper.arms[0][1].rollout.duration
    paper_g = paper.arms[0][1].evolve.generations
    doc = {"schema": common.SCHEMA, "part": "sweep", "meta": common.metadata(native.default_threads()),
           "config": {"seeds": seeds, "horizon_s": horizon_s, "generations": generations, "backends": backends,
                      "paper_horizon_s": paper_h, "paper_generations": paper_g,
                      "native_max_batch": physics.native_max_batch(), "overrides": list(overrides)},
           "results": []}
    for s in seeds:
        for backend in backends:
            timing = [f"evolve.n_runs={s}", f"evolve.generations={generations}",
                      f"rollout.duration={horizon_s}", f"robot.backend={backend}"]
            sweep = config_lib.sweep_from_data(study_config.PAPER_BOTH, [*overrides, *timing],
                                               "the embedded paper_both sweep", "paper_both")
            batch = sum(problem_lib.generation_batch(cfg) for _, cfg in sweep.arms)
            if physics.ENGINES[physics.choose(backend, batch)].host:
                _time_run_sweep(out, doc, sweep, s, backend, batch, horizon_s, console)
            else:
                _time_scans(out, doc, sweep, s, backend, batch, horizon_s, generations, console)
    return doc


def _row(doc: dict, s: int, backend: str, scan: str, batch: int, timed: str) -> dict:
    r = {"seeds_per_arm": s, "backend": backend, "scan": scan, "timed": timed, "batch": batch,
         "auto_picks": physics.choose("auto", batch), "generation_wall_s": []}
    doc["results"].append(r)
    return r


def _finish(r: dict, doc: dict, sweep, horizon_s: float) -> None:
    """A row's derived fields from its generation walls (the first compiles; the steady wall is the
    median of the others)."""
    w = r["generation_wall_s"]
    steady = common.median(w[1:]) if len(w) > 1 else w[0]
    control_steps = sweep.arms[0][1].robot.steps(horizon_s)
    r["compile_s_est"] = max(0.0, w[0] - steady) if len(w) > 1 else None
    r["ms_per_control_step"] = 1e3 * steady / control_steps
    # The fastest steady call: on a machine shared with other work, the least disturbed sample.
    r["best_ms_per_control_step"] = 1e3 * min(w[1:] or w) / control_steps
    r["gen_s_at_paper_horizon"] = steady * doc["config"]["paper_horizon_s"] / horizon_s
    r["paper_sweep_s_projected"] = (r["compile_s_est"] or 0.0) + doc["config"]["paper_generations"] * \
        r["gen_s_at_paper_horizon"]
    r["physics_steps_per_s"] = r["batch"] * round(horizon_s / sweep.arms[0][1].robot.timestep) / steady


def _print(console, r: dict) -> None:
    scans = "one scan" if r["scan"] == "one" else "a scan per arm"
    console.print(f"  S={r['seeds_per_arm']:<4d} B={r['batch']:<6d} {r['backend']:<7s} {scans:<15s} generations "
                  f"{', '.join(f'{x:.2f}' for x in r['generation_wall_s'])} s ({r['ms_per_control_step']:.1f} ms per "
                  f"control step); paper sweep projected {r['paper_sweep_s_projected']:.0f} s")


def _time_run_sweep(out: Path, doc: dict, sweep, s: int, backend: str, batch: int, horizon_s: float,
                    console) -> None:
    """The real `evolve.run_sweep` (checkpoints and logs included), timed generation by generation; on
    an engine of the host (native) each arm has its own scan."""
    r = _row(doc, s, backend, "per arm", batch, "run_sweep")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        def progress(done, total, rows):
            r["generation_wall_s"].append(next(iter(rows.values()))["wall_s"])
            files.write_json(out, doc)

        evolve.run_sweep(sweep, Path(tmp) / "sweep", progress=progress)
    r["process_wall_s"] = time.perf_counter() - t0
    _finish(r, doc, sweep, horizon_s)
    files.write_json(out, doc)
    _print(console, r)


def _time_scans(out: Path, doc: dict, sweep, s: int, backend: str, batch: int, horizon_s: float,
                generations: int, console) -> None:
    """On an engine of the JAX device (MJX): the sweep's generation program with every arm in one scan
    and with one scan per arm (`evolve.sweep_program`, what `run_sweep` runs), called in turn
    `generations` times each on the same states (the first call compiles), so that both meet the same
    machine load; the one-scan row carries the ratio of their times per control step."""
    rows = {scan: _row(doc, s, backend, scan, batch, "program, interleaved") for scan in ("one", "per arm")}
    t0 = time.perf_counter()
    programs = {}
    for _ in range(generations):
        for scan, r in rows.items():
            if scan not in programs:
                programs[scan] = evolve.sweep_program(sweep, one_scan=scan == "one")
            generation, states, engine = programs[scan]
            with physics.device(engine):
                tg = time.perf_counter()
                jax.block_until_ready(generation(states))
            r["generation_wall_s"].append(time.perf_counter() - tg)
            files.write_json(out, doc)
    for r in rows.values():
        r["process_wall_s"] = time.perf_counter() - t0
        _finish(r, doc, sweep, horizon_s)
        _print(console, r)
    ratio = rows["per arm"]["ms_per_control_step"] / rows["one"]["ms_per_control_step"]
    best = rows["per arm"]["best_ms_per_control_step"] / rows["one"]["best_ms_per_control_step"]
    rows["one"]["per_arm_over_one_scan"] = ratio
    rows["one"]["per_arm_over_one_scan_best"] = best
    files.write_json(out, doc)
    console.print(f"  S={s:<4d} {backend}: one scan for both arms is {ratio:.2f}x as fast per control step as "
                  f"one scan per arm (medians; {best:.2f}x between the fastest calls)")


def sweep_markdown(doc: dict) -> str:
    c = doc["config"]
    over = f", overrides {' '.join(c['overrides'])}" if c.get("overrides") else ""
    lines = [f"Paper sweep (2 arms x S seeds per arm{over}), {c['generations']} generations at {c['horizon_s']} s "
             f"timed; projected to {c['paper_generations']} generations x {c['paper_horizon_s']} s.", "",
             "| S per arm | B | backend | scans | auto picks | gen s (timed) | ms / control step (fastest) | "
             "per arm / one scan (fastest) | compile s (est.) | gen s at 120 s | paper sweep s (projected) | "
             "physics steps/s |",
             "|---:|---:|---|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["results"]:
        w = r.get("generation_wall_s") or []
        lines.append("| " + " | ".join([
            str(r["seeds_per_arm"]), str(r["batch"]), r["backend"], r.get("scan", "per arm"), r["auto_picks"],
            common.fmt(common.median(w[1:]) if len(w) > 1 else (w[0] if w else None), ".2f"),
            _pair(r.get("ms_per_control_step"), r.get("best_ms_per_control_step"), ".1f"),
            _pair(r.get("per_arm_over_one_scan"), r.get("per_arm_over_one_scan_best"), ".2f"),
            common.fmt(r.get("compile_s_est"), ".1f"),
            common.fmt(r.get("gen_s_at_paper_horizon"), ".1f"), common.fmt(r.get("paper_sweep_s_projected"), ".0f"),
            common.fmt_rate(r.get("physics_steps_per_s")),
        ]) + " |")
    return "\n".join(lines)


def _pair(x: float | None, best: float | None, spec: str) -> str:
    """"median (fastest)", or one of them where the other is missing."""
    if x is None or best is None:
        return common.fmt(x if best is None else best, spec)
    return f"{format(x, spec)} ({format(best, spec)})"
