"""The learning loop's choices, alone and together, on saved and random gaits (issue 17; docs/fidelity.md).

Every setting is one jitted, vmapped call over genomes x noise draws on the nominal robot (hip damping
0.15, ground friction 1): the winners of the two committed paper-scale studies (benchmarks/
reproduce_paper_cpu_native and reproduce_paper_cpu_h200: adapt-in-evo's best genome and the selected
adapt-after-evo genome), the paper's two Table 1 "result" genomes (with Table 2's gains; study_fidelity.py),
and --random generation-0 adapt-in-evo genomes (CMA-ES's first samples: N(Table 1 initial, 0.3^2) in the
normalised search space, fixed PID). Reported per rollout and as mean ± std over draws per genome:
RMSE after learning (rollout.rmse_window_start .. end), distance and forward displacement in the 30-50 s
window, fields per leg, overflow, max |u_pl|, max applied torque, falls.

A setting is a name, robot / cerebellum overrides and the controller; SETTINGS lists them, `--settings`
picks some (comma-separated names). The JSON is written after every setting.

    python scripts/fidelity_matrix.py --out docs/fidelity/matrix_cpu.json                 # all, 60 s
    python scripts/fidelity_matrix.py --show docs/fidelity/matrix_cpu.json                # the markdown table
    python scripts/fidelity_matrix.py --settings authors --duration 120 --noise 0.05 --draws 4 \
        --random 12 --max-rfs 128 --out docs/fidelity/capacity.json                       # capacity
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import mjx_fable  # noqa: F401  (first: quiet mjx import, jaxlib XLA:CPU workaround)

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from mjx_fable import genome, physics, robot, rollout
from mjx_fable.control import cerebellum

ROOT = Path(__file__).resolve().parents[1]
STUDIES = ("reproduce_paper_cpu_native", "reproduce_paper_cpu_h200")

# What main had before issue 17, and what the DTU group's code does (docs/decisions.md cites each).
# Every choice pinned, so that a setting means the same whatever the defaults become.
OLD_CB = dict(update_D=True, lwpr_target="clipped", purkinje_order="before", purkinje_fields="all",
              purkinje_output="pl", purkinje_leak=0.0, purkinje_antiwindup=False, output_ramp=0.0)
AUTHORS_CB = dict(update_D=False, lwpr_target="unclipped", purkinje_order="after", purkinje_fields="trusted",
                  purkinje_output="pl", purkinje_leak=0.0, purkinje_antiwindup=False, output_ramp=0.0)
# Issue 25: the SDF's contact (convex hulls of the collision meshes) and its leg numbering are the robot;
# the pre-issue-25 robot (1 cm feet, Table 1's leg names) is pinned where a setting means it.
SDF = dict(collision="sdf_hulls", leg_order="sdf")
OLD_ROBOT = dict(control_period=0.01, actuator="direct", collision="feet", leg_order="table1")
SHIPPED_CB = dict(update_D=False, lwpr_target="clipped", purkinje_order="after", purkinje_fields="trusted",
                  purkinje_output="pl", purkinje_leak=1e-3, purkinje_antiwindup=False, output_ramp=0.0)
GAZEBO = dict(control_period=0.02, actuator="gazebo_effort", effort_duration=0.08, collision="feet", leg_order="table1")
DIRECT_20 = dict(control_period=0.02, actuator="direct", collision="feet", leg_order="table1")

SETTINGS = {
    # Issue 25 (docs/fidelity.md section 6): the new default robot, PID alone and the cerebellum with its
    # LWPR indexed by the measured or the desired angles, under each actuator; every other loop choice as
    # shipped (authors' loop, clipped target, leak 1e-3).
    "sdf:pid_direct": ({**DIRECT_20, **SDF}, {}, "pid"),
    "sdf:pid_gazebo": ({**GAZEBO, **SDF}, {}, "pid"),
    "sdf:cb_measured_direct": ({**DIRECT_20, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "measured"}, "pid+cerebellum"),
    "sdf:cb_desired_direct": ({**DIRECT_20, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired"}, "pid+cerebellum"),
    "sdf:cb_measured_gazebo": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "measured"}, "pid+cerebellum"),
    "sdf:cb_desired_gazebo": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired"}, "pid+cerebellum"),
    # The default since the fade-in (docs/decisions.md, "Fading the cerebellum in"): u_im faded in over 5 s.
    "sdf:cb_desired_gazebo+ramp5": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired", "output_ramp": 5.0},
                                    "pid+cerebellum"),
    "sdf:cb_desired_gazebo+ramp2": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired", "output_ramp": 2.0},
                                    "pid+cerebellum"),
    "sdf:cb_desired_gazebo+ramp10": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired", "output_ramp": 10.0},
                                     "pid+cerebellum"),
    "sdf:cb_desired_gazebo+no_leak": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired", "purkinje_leak": 0.0},
                                      "pid+cerebellum"),
    "sdf:cb_desired_gazebo+unclipped": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired",
                                                            "lwpr_target": "unclipped"}, "pid+cerebellum"),
    "sdf:cb_desired_gazebo+beta0.02": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired", "beta": 0.02},
                                       "pid+cerebellum"),
    "sdf:cb_desired_gazebo+no_purkinje": ({**GAZEBO, **SDF}, {**SHIPPED_CB, "lwpr_inputs": "desired", "beta": 0.0},
                                          "pid+cerebellum"),
    # The same robot with one of issue 25's choices undone, PID + gazebo (the tracking actuator).
    "feet_table1:pid_gazebo": ({**GAZEBO, "collision": "feet", "leg_order": "table1"}, {}, "pid"),
    "hulls_table1:pid_gazebo": ({**GAZEBO, "collision": "sdf_hulls", "leg_order": "table1"}, {}, "pid"),
    "boxes_sdf:pid_gazebo": ({**GAZEBO, "collision": "sdf_boxes", "leg_order": "sdf"}, {}, "pid"),
    "feet_table1:cb_measured_direct": ({**DIRECT_20, "collision": "feet", "leg_order": "table1"},
                                       {**SHIPPED_CB, "lwpr_inputs": "measured"}, "pid+cerebellum"),
    # PID alone under each actuator / period.
    "pid_10ms": (OLD_ROBOT, {}, "pid"),
    "pid_20ms": (DIRECT_20, {}, "pid"),
    "pid_gazebo": (GAZEBO, {}, "pid"),
    # The cerebellum: main before, then each of the authors' choices alone, then together.
    "old": (OLD_ROBOT, OLD_CB, "pid+cerebellum"),
    "old+update_D_off": (OLD_ROBOT, {**OLD_CB, "update_D": False}, "pid+cerebellum"),
    "old+unclipped": (OLD_ROBOT, {**OLD_CB, "lwpr_target": "unclipped"}, "pid+cerebellum"),
    "old+after": (OLD_ROBOT, {**OLD_CB, "purkinje_order": "after"}, "pid+cerebellum"),
    "old+trusted": (OLD_ROBOT, {**OLD_CB, "purkinje_fields": "trusted"}, "pid+cerebellum"),
    "old+20ms": (DIRECT_20, OLD_CB, "pid+cerebellum"),
    "old+gazebo": (GAZEBO, OLD_CB, "pid+cerebellum"),
    "authors_cb_10ms": (OLD_ROBOT, AUTHORS_CB, "pid+cerebellum"),
    "authors_cb_20ms": (DIRECT_20, AUTHORS_CB, "pid+cerebellum"),
    "authors": (GAZEBO, AUTHORS_CB, "pid+cerebellum"),
    "authors+dcn": (GAZEBO, {**AUTHORS_CB, "purkinje_output": "dcn"}, "pid+cerebellum"),
    "authors+antiwindup": (GAZEBO, {**AUTHORS_CB, "purkinje_antiwindup": True}, "pid+cerebellum"),
    # The shipped choice (authors' cerebellum, 20 ms, direct) and the Purkinje bounds and geometry on it.
    "authors_cb_20ms+antiwindup": (DIRECT_20, {**AUTHORS_CB, "purkinje_antiwindup": True}, "pid+cerebellum"),
    "authors_cb_20ms+leak": (DIRECT_20, {**AUTHORS_CB, "purkinje_leak": 1e-3}, "pid+cerebellum"),
    "authors_cb_20ms+dcn": (DIRECT_20, {**AUTHORS_CB, "purkinje_output": "dcn"}, "pid+cerebellum"),
    "authors_cb_20ms+sdf_boxes": ({**DIRECT_20, "collision": "sdf_boxes"}, AUTHORS_CB, "pid+cerebellum"),
    "pid_20ms+sdf_boxes": ({**DIRECT_20, "collision": "sdf_boxes"}, {}, "pid"),
    "authors_cb_20ms+clipped": (DIRECT_20, {**AUTHORS_CB, "lwpr_target": "clipped"}, "pid+cerebellum"),
    "authors_cb_20ms+clipped+antiwindup": (DIRECT_20, {**AUTHORS_CB, "lwpr_target": "clipped",
                                                       "purkinje_antiwindup": True}, "pid+cerebellum"),
    "authors_cb_20ms+clipped+leak": (DIRECT_20, {**AUTHORS_CB, "lwpr_target": "clipped", "purkinje_leak": 1e-3},
                                     "pid+cerebellum"),
    "authors_cb_20ms+clipped+leg_order_sdf": ({**DIRECT_20, "leg_order": "sdf"}, {**AUTHORS_CB, "lwpr_target": "clipped"},
                                              "pid+cerebellum"),
    "pid_20ms+leg_order_sdf": ({**DIRECT_20, "leg_order": "sdf"}, {}, "pid"),
    "pid_gazebo+leg_order_sdf": ({**GAZEBO, "leg_order": "sdf"}, {}, "pid"),
    "pid_gazebo+sdf_boxes": ({**GAZEBO, "collision": "sdf_boxes"}, {}, "pid"),
    # What ships (docs/decisions.md): the authors' loop with the clipped target and the leak, 20 ms, direct.
    "shipped": (DIRECT_20, {**AUTHORS_CB, "lwpr_target": "clipped", "purkinje_leak": 1e-3}, "pid+cerebellum"),
    "authors_cb_20ms+before": (DIRECT_20, {**AUTHORS_CB, "purkinje_order": "before"}, "pid+cerebellum"),
    "authors_cb_20ms+all_fields": (DIRECT_20, {**AUTHORS_CB, "purkinje_fields": "all"}, "pid+cerebellum"),
}


def load_genomes(n_random: int, seed: int) -> list[tuple[str, bool, dict]]:
    """(name, evolve_pid, physical parameters) of every genome the matrix runs."""
    out = []
    for study in STUDIES:
        folder = ROOT / "benchmarks" / study
        rec = json.loads((folder / "evolution" / "adapt_in_evo" / "best_genome.json").read_text())
        out.append((f"{study}:adapt_in_evo", False, {**rec["runs"][0]["params"], **rec["pid"]}))
        win = json.loads((folder / "select" / "winners.json").read_text())["winners"][0]
        out.append((f"{study}:adapt_after_evo", True, dict(win["params"])))
    out.append(("paper_table1:adapt_in_evo", False, dict(genome.TABLE1_RESULTS["adapt_in_evo"])))
    out.append(("paper_table1:adapt_after_evo", True, dict(genome.TABLE1_RESULTS["adapt_after_evo"])))
    g14 = genome.genome_spec(evolve_pid=False)
    z = genome.initial_search(g14) + 0.3 * jax.random.normal(jax.random.key(seed), (n_random, g14.size))  # CMA-ES gen 0
    for i in range(n_random):
        x = np.asarray(genome.to_physical(g14, z[i]))
        out.append((f"random_gen0_{i}", False, {**genome.as_dict(g14, x), **genome.TABLE2_INITIAL}))
    return out


def evolved_genomes(study: Path) -> list[tuple[str, bool, dict]]:
    """Both arms' winners of a reproduce folder, one per run (gaits evolved on the robot the study ran):
    the ones its selection chose (select/winners.json) once it has run, else each run's best genome of
    the evolution (in progress: its best so far)."""
    out = []
    winners = study / "select" / "winners.json"
    chosen = json.loads(winners.read_text())["winners"] if winners.is_file() else None
    for arm, evolve_pid in (("adapt_after_evo", True), ("adapt_in_evo", False)):
        rec = json.loads((study / "evolution" / arm / "best_genome.json").read_text())
        runs = rec["runs"] if chosen is None else [w for w in chosen if w["arm"] == arm]
        for r in runs:
            params = dict(r["params"]) if evolve_pid else {**r["params"], **rec["pid"]}
            out.append((f"{'evolved' if chosen is None else 'winner'}:{arm}/run{r['run']}", evolve_pid, params))
    return out


PITCH_EVERY = 5  # control steps between the trace records the torso's pitch is read from (10 Hz at 20 ms)


def torso_pitch_deg(qpos: np.ndarray) -> np.ndarray:
    """The torso's pitch from the free joint's quaternion (w, x, y, z) in qpos[..., 3:7], deg: the angle of
    its long axis (the nose, body +x) above the horizontal, nose up > 0."""
    w, x, y, z = (qpos[..., i] for i in range(3, 7))
    nose_z = 2.0 * (x * z - w * y)  # z-component of R e_x
    return np.degrees(np.arcsin(np.clip(nose_z, -1.0, 1.0)))


def params_of(genomes, rcfg: rollout.RolloutConfig) -> rollout.Params:
    g17 = genome.genome_spec(evolve_pid=True)
    rows = []
    for _, _, p in genomes:
        x = jnp.asarray(genome.from_dict(g17, p), jnp.float32)  # every genome as 17-D (PID explicit)
        c, g = genome.decode(g17, x, fixed_pid=genome.FIXED_PID, coupling=rcfg.coupling, gamma=rcfg.gamma)
        rows.append(rollout.Params(c, g))
    return jax.tree.map(lambda *a: jnp.stack(a), *rows)


def run_setting(name, genomes, args) -> dict:
    rob_over, cb_over, controller = SETTINGS[name]
    rc = robot.RobotConfig(**rob_over)
    cb = cerebellum.CerebellumConfig(max_rfs=args.max_rfs, **cb_over)
    short = args.duration < 50.0  # a smoke run: the window and learning phase scale with it
    rcfg = rollout.RolloutConfig(duration=args.duration, window_start=0.6 * args.duration if short else 30.0,
                                 window_end=args.duration if short else 50.0, controller=controller,
                                 rmse_window_start=args.duration / 3 if short else 20.0, trace_every=PITCH_EVERY)
    m = robot.load_model(rc)
    spec = rollout.make_spec(rc, rcfg, m, cb)
    n_g, n_d = len(genomes), args.draws
    params = jax.tree.map(lambda a: jnp.repeat(a, n_d, axis=0), params_of(genomes, rcfg))  # genome-major
    variants = robot.stack_variants([robot.make_variant(robot.NOMINAL_DAMPING, args.noise, 1.0)] * (n_g * n_d))
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(args.seed), i))(jnp.tile(jnp.arange(n_d), n_g))
    spec = rollout.for_call(spec, n_g * n_d)
    t0 = time.time()
    with physics.device(spec.backend):
        fn = rollout.make_evaluate_flat(spec)
        met, trace = fn(*physics.to_device(spec.backend, (mjx.put_model(m), variants, params, keys)))
        met = jax.tree.map(np.asarray, met)
        qpos = np.asarray(trace.qpos)
        pitch = torso_pitch_deg(qpos)  # (B, records), nose up > 0
        flipped = 1.0 - 2.0 * (qpos[..., 4] ** 2 + qpos[..., 5] ** 2) < 0.0  # the torso's up axis below horizontal
        t_rec = np.asarray(trace.t)[0]
        fall_time = np.where(flipped.any(axis=1), t_rec[np.argmax(flipped, axis=1)], np.nan)
    wall = time.time() - t0
    per = {
        "rmse_window": met.rmse_window, "distance": met.distance, "forward": met.forward,
        "fields_max": np.max(met.n_rfs_max, axis=-1), "overflow": np.sum(met.n_overflow, axis=-1),
        "max_abs_u_pl": met.max_abs_u_pl, "max_abs_applied": met.max_abs_applied,
        "fallen": met.fallen.astype(float), "invalid": met.invalid.astype(float),
        "pitch_max_deg": np.max(np.abs(pitch), axis=1), "pitch_mean_deg": np.mean(np.abs(pitch), axis=1),
        "nose_up_max_deg": np.max(pitch, axis=1),
        "fall_time_s": fall_time,  # first trace record (10 Hz) with the torso flipped; NaN: never
    }
    rows = {}
    for gi, (gname, _, _) in enumerate(genomes):
        sl = slice(gi * n_d, (gi + 1) * n_d)
        rows[gname] = {k: {"mean": float(np.nanmean(v[sl])) if np.isfinite(v[sl]).any() else None,
                           "std": float(np.nanstd(v[sl])) if np.isfinite(v[sl]).any() else None,
                           "values": [float(a) if np.isfinite(a) else None for a in v[sl]]} for k, v in per.items()}
        rows[gname]["fields_per_leg_max"] = np.max(met.n_rfs_max[sl], axis=0).tolist()
    groups = {"evolved": [g for g, *_ in genomes if g.startswith(("evolved:", "winner:"))],
              "winners": [g for g, *_ in genomes if g.startswith("reproduce")],
              "paper_table1": [g for g, *_ in genomes if g.startswith("paper")],
              "random_gen0": [g for g, *_ in genomes if g.startswith("random")]}
    summary = {}
    for grp, names in groups.items():
        idx = np.concatenate([np.arange(i * n_d, (i + 1) * n_d) for i, (g, *_) in enumerate(genomes) if g in names]) \
            if names else np.zeros(0, int)
        if idx.size:
            summary[grp] = {k: {"mean": float(np.nanmean(v[idx])) if np.isfinite(v[idx]).any() else None,
                                "std": float(np.nanstd(v[idx])) if np.isfinite(v[idx]).any() else None}
                            for k, v in per.items()}
            summary[grp]["falls"] = int(np.sum(per["fallen"][idx]))
            summary[grp]["rollouts"] = int(idx.size)
    return {"robot": dataclasses.asdict(rc), "cerebellum": dataclasses.asdict(cb), "controller": controller,
            "backend": spec.backend, "wall_s": wall, "genomes": rows, "summary": summary}


def markdown(doc: dict) -> str:
    """One row per setting and genome group: mean ± std over the group's rollouts, falls counted."""
    lines = ["| setting | genomes | RMSE after 20 s (rad) | distance 30-50 s (m) | fields per leg (max) | overflow | "
             "max abs u_pl (N m) | max applied (N m) | max abs pitch (deg) | falls |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    def pitch(v):  # matrices measured before issue 25 have no pitch
        return f"{v['pitch_max_deg']['mean']:.0f} ± {v['pitch_max_deg']['std']:.0f}" if "pitch_max_deg" in v else "-"

    for name, st in doc["settings"].items():
        for grp, v in st["summary"].items():
            f = lambda k, d=2: f"{v[k]['mean']:.{d}f} ± {v[k]['std']:.{d}f}"  # noqa: E731
            lines.append(f"| {name} | {grp} | {f('rmse_window', 3)} | {f('distance')} | {v['fields_max']['mean']:.0f} | "
                         f"{v['overflow']['mean']:.0f} | {f('max_abs_u_pl', 1)} | {v['max_abs_applied']['mean']:.2f} | "
                         f"{pitch(v)} | {v['falls']}/{v['rollouts']} |")
    return "\n".join(lines)


def main():
    if len(os.sys.argv) == 3 and os.sys.argv[1] == "--show":
        for path in os.sys.argv[2].split(","):
            print(markdown(json.loads(Path(path).read_text())))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--settings", default=",".join(SETTINGS), help="comma-separated names of SETTINGS")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--noise", type=float, default=0.02, help="encoder noise of every rollout (fraction)")
    ap.add_argument("--draws", type=int, default=3, help="noise draws per genome")
    ap.add_argument("--random", type=int, default=8, help="random generation-0 adapt-in-evo genomes")
    ap.add_argument("--max-rfs", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--evolved", type=Path, help="a reproduce folder: add each run's best genome of both arms")
    ap.add_argument("--evolved-only", action="store_true", help="run only the --evolved genomes")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    names = [s for s in args.settings.split(",") if s]
    unknown = [s for s in names if s not in SETTINGS]
    if unknown:
        ap.error(f"--settings: unknown {unknown}; known: {list(SETTINGS)}")
    genomes = [] if args.evolved_only else load_genomes(args.random, args.seed)
    if args.evolved:
        genomes += evolved_genomes(args.evolved)
    doc = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax_backend": jax.default_backend(),
                       "devices": [str(d) for d in jax.devices()]},
           "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
           "genomes": [{"name": n, "evolve_pid": e, "params": p} for n, e, p in genomes], "settings": {}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for name in names:
        doc["settings"][name] = run_setting(name, genomes, args)
        args.out.write_text(json.dumps(doc, indent=1))
        s = doc["settings"][name]["summary"]
        line = " | ".join(f"{g}: rmse {v['rmse_window']['mean']:.3f}±{v['rmse_window']['std']:.3f} "
                          f"d {v['distance']['mean']:.2f} fields {v['fields_max']['mean']:.0f} "
                          f"ovf {v['overflow']['mean']:.0f} upl {v['max_abs_u_pl']['mean']:.2f} "
                          f"pitch {v['pitch_max_deg']['mean']:.0f} falls {v['falls']}/{v['rollouts']}"
                          for g, v in s.items())
        print(f"{name:18s} {doc['settings'][name]['wall_s']:6.1f}s  {line}", flush=True)


if __name__ == "__main__":
    main()
