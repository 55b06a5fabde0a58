"""The winner's curse of a committed study (issue 25; BENCHMARKS.md "The winner's curse").

Each run's best individual (best_genome.json of each arm of STUDY/evolution) is the maximum of every
score its evolution drew, so its fitness overstates it. This re-evaluates each run's best with its own
evolution's controller (adapt-after-evo: PID alone; adapt-in-evo: PID + cerebellum), robots and horizon,
over --draws encoder-noise draws at each --noise level (a floor on the robots' own noise;
experiments.reevaluate, the study's selection code), and prints per run and arm the fitness beside the
re-evaluation's mean ± std, its falls, and the curse = fitness - mean.

    python scripts/winners_curse.py benchmarks/reproduce_paper_cpu_native_s10 --draws 10 --noise 0,0.02 \
        --out benchmarks/winners_curse_s10_cpu.json

At noise 0 the draws are one deterministic rollout each (repeated in another batch: float32's rounding of
another batch layout is the only difference), so that row says whether the fitness reproduces at all.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import mjx_fable  # noqa: F401  (first: quiet mjx import)

import jax
import numpy as np

from mjx_fable import config as config_lib

from mjx_fable import study_config
from mjx_fable import experiments, genome
from mjx_fable.study import records


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", type=Path, help="a reproduce folder")
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--noise", default="0,0.02", help="comma-separated noise floors (fractions of the signal)")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    saved = args.study / records.STUDY_FILE
    study = study_config.load_study(saved, scale=str(config_lib.read_yaml(saved).get("scale", "paper")))
    st = study.study
    n_runs = study.sweep.arm("adapt_in_evo").evolve.n_runs
    doc = {"study": str(args.study), "draws": args.draws, "machine": {"platform": platform.platform(),
           "cpus": os.cpu_count(), "jax_backend": jax.default_backend()}, "levels": {}}
    for level in [float(x) for x in args.noise.split(",")]:
        rows = []
        for arm in study_config.STUDY_ARMS:
            cfg = study.sweep.arm(arm)
            gspec = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
            path = args.study / "evolution" / arm / "best_genome.json"
            cands, fitness = [], []
            for run in range(n_runs):
                x, rec = experiments.load_genome(path, gspec, run)
                cands.append(experiments.Controller(f"{arm}/run{run}", arm, run, cfg, np.asarray(x, np.float32)))
                fitness.append(float(rec["distance_m"] or 0.0))
            t0 = time.time()
            table = experiments.reevaluate(cands, st, args.draws, level, cfg.rollout.controller).table
            wall = time.time() - t0
            scores = experiments.candidate_scores(table, len(cands), cfg.evolve.fitness_fall)
            for run, (f, sc) in enumerate(zip(fitness, scores)):
                rows.append({"arm": arm, "run": run, "controller": cfg.rollout.controller, "fitness_m": f,
                             "mean_m": sc["mean"], "std_m": sc["std"], "min_m": float(np.min(table["distance"][table["candidate"] == run])),
                             "max_m": float(np.max(table["distance"][table["candidate"] == run])),
                             "fallen": sc["fallen"], "draws": sc["rollouts"], "curse_m": f - sc["mean"]})
            print(f"noise {level:g} {arm}: {len(cands)} genomes x {args.draws} draws in {wall:.1f} s", flush=True)
        doc["levels"][f"{level:g}"] = rows
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(markdown(doc))


def markdown(doc: dict) -> str:
    lines = []
    for level, rows in doc["levels"].items():
        lines += ["", f"Noise floor {float(level) * 100:g} %, {doc['draws']} draws per genome:", "",
                  "| arm | run | fitness (m) | re-evaluated mean ± std (min-max) | falls | curse (m) |",
                  "|---|---:|---:|---:|---:|---:|"]
        for r in rows:
            lines.append(f"| {r['arm']} | {r['run']} | {r['fitness_m']:.3f} | {r['mean_m']:.3f} ± {r['std_m']:.3f} "
                         f"({r['min_m']:.2f}-{r['max_m']:.2f}) | {r['fallen']} / {r['draws']} | {r['curse_m']:+.3f} |")
        for arm in study_config.STUDY_ARMS:
            c = [r["curse_m"] for r in rows if r["arm"] == arm]
            f = [r["fitness_m"] for r in rows if r["arm"] == arm]
            m = [r["mean_m"] for r in rows if r["arm"] == arm]
            lines.append(f"| {arm} | mean | {np.mean(f):.3f} | {np.mean(m):.3f} | | {np.mean(c):+.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
