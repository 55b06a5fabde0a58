"""`mjx-fable bench --part sweep`: the paper's two evolutions as one sweep at S seeds per arm, per
physics backend, timed generation by generation and projected to the paper's protocol."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from mjx_fable import config as config_lib
from mjx_fable import evolve, files, physics
from mjx_fable.bench import common
from mjx_fable.physics import native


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
    paper = config_lib.sweep_from_data(config_lib.PAPER_BOTH, [], "the embedded paper_both sweep", "paper_both")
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
            common.fmt(w[-1] if w else None, ".2f"), common.fmt(r.get("compile_s_est"), ".1f"),
            common.fmt(r.get("gen_s_at_paper_horizon"), ".1f"), common.fmt(r.get("paper_sweep_s_projected"), ".0f"),
            common.fmt_rate(r.get("physics_steps_per_s")),
        ]) + " |")
    return "\n".join(lines)
