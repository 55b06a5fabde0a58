"""A late fall of a study winner, traced (issue 25's note): one winner of a reproduce folder at 5 % encoder
noise, 120 s, nominal robot, PID alone and PID + cerebellum (with the 5 s fade-in, cerebellum.output_ramp=5,
which a study's config written before it reads as 0) on the same noise key (`render.genome_trace`): whether it flips, how far the torso tilts after 20 s (the
body z axis's world z, 1 = upright), leg 1's applied torque and command (p99), and the RMSE after learning.

    python scripts/late_fall.py benchmarks/reproduce_paper_cpu_native_s10_sdf adapt_after_evo 3 --seed 1
"""

import argparse
import json
from pathlib import Path

import numpy as np

from mjx_fable import config, genome, render


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path)
    ap.add_argument("arm")
    ap.add_argument("run", type=int)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    winners = json.loads((a.study / "select" / "winners.json").read_text())["winners"]
    rec = next(r for r in winners if r["arm"] == a.arm and r["run"] == a.run)
    for ctrl in ("pid", "pid+cerebellum"):
        cfg = config.load(a.study / "evolution" / a.arm / "config.yaml",
                          ["rollout.duration=120", "rollout.trace_every=5", f"rollout.controller={ctrl}",
                           "cerebellum.output_ramp=5"])
        gs = genome.genome_spec(evolve_pid=cfg.evolve.evolve_pid)
        x = np.asarray([rec["params"][n] for n in gs.names], np.float32)
        tr, met = render.genome_trace(cfg, x, damping=0.15, noise=0.05, schedule=((0.0, 1.0),), seed=a.seed)
        quat, t = tr["qpos"][:, 3:7], tr["t"]
        upz = 1 - 2 * (quat[:, 1] ** 2 + quat[:, 2] ** 2)
        late = t > 20
        flip = float(t[np.argmax(upz < 0)]) if np.any(upz < 0) else None
        print(json.dumps({"controller": ctrl, "fallen": bool(met["fallen"]), "flip_s": flip,
                          "min_upz_after_20s": round(float(upz[late].min()), 3),
                          "leg1_applied_p99": round(float(np.percentile(np.abs(tr["applied"][late, 0]), 99)), 2),
                          "leg1_command_p99": round(float(np.percentile(np.abs(tr["torque"][late, 0]), 99)), 2),
                          "rmse_window": round(float(met["rmse_window"]), 4)}))


if __name__ == "__main__":
    main()
