"""`mjx-fable bench --part settings`: the physics settings table.

For each combination in `SETTINGS` (foot shape, torso contact, friction cone, solver and line-search
iterations), in one process:

* the full rollout (`rollout.controller`, by default pid+cerebellum) at the throughput batch B (16384 on
  a GPU), and bare `mjx.step` at the same batch and settings (throughput.bench_mjx_step): physics
  steps/s and rollout / bare, the share of the physics the controller leaves;
* the rollout's latency at B = 1 and 10 (ms per control step);
* the contacts and constraint rows native MuJoCo builds for that model after 0.4 s standing (what the
  solver has to work through per step).
"""

from __future__ import annotations

import time
from pathlib import Path

import mujoco

from mjx_fable import files
from mjx_fable.bench import common, throughput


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
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    for _ in range(int(round(0.4 / m.opt.timestep))):
        mujoco.mj_step(m, d)
    return {"contacts": int(d.ncon), "constraint_rows": int(d.nefc)}


def run_settings(out: Path, steps: int, batch: int, latency_batches: list[int], repeats: int,
                 controller: str, only: list[int] | None, seed: int, console) -> dict:
    chosen = [(i, s) for i, s in enumerate(SETTINGS) if only is None or i in only]
    doc = {
        "schema": common.SCHEMA,
        "part": "settings",
        "meta": common.metadata(0),
        "config": {"steps": steps, "batch": batch, "latency_batches": latency_batches, "repeats": repeats,
                   "controller": controller},
        "results": [],
    }
    for i, (name, overrides) in chosen:
        t0 = time.perf_counter()
        s = common.make_setup(steps, ["robot.backend=mjx", *overrides, f"rollout.controller={controller}"])
        rc = s.cfg.robot
        r = {"index": i, "name": name, "overrides": list(overrides), "foot": rc.foot,
             "torso_contact": rc.torso_contact, "cone": rc.cone, "iterations": rc.iterations,
             "ls_iterations": rc.ls_iterations, "physics_steps": s.physics_steps,
             **constraint_counts(s.m)}
        doc["results"].append(r)
        r["rollout"] = throughput.bench_rollout(s, batch, repeats, seed)
        files.write_json(out, doc)
        r["mjx_step"] = throughput.bench_mjx_step(s, batch, repeats, seed)
        r["rollout_vs_bare"] = r["mjx_step"]["wall_s"] / r["rollout"]["wall_s"]
        files.write_json(out, doc)
        r["latency"] = {}
        for b in latency_batches:
            lat = throughput.bench_rollout(s, b, repeats, seed)
            r["latency"][str(b)] = {"ms_per_control_step": lat["us_per_control_step"] / 1e3,
                                    "compile_s": lat["compile_s"], "invalid": lat["invalid"]}
            files.write_json(out, doc)
        console.print(
            f"  {name:<30s} {common.fmt_rate(r['rollout']['physics_steps_per_s'])} phys steps/s at B={batch}, "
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
            common.fmt_rate(ro.get("physics_steps_per_s")), common.fmt_rate(ms.get("physics_steps_per_s")),
            common.fmt(r.get("rollout_vs_bare"), ".2f"),
            *[common.fmt(lat.get(str(x), {}).get("ms_per_control_step"), ".2f") for x in lats],
            str(ro.get("invalid", "-")),
        ]) + " |")
    return "\n".join(lines)
