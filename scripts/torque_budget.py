"""The torque a saved genome's reference needs, and the tracking floor under the motor limit (issue 17).

For each genome (a best_genome.json, a run folder, a reproduce folder's winners, or the paper's Table 1
results) this runs `mjx_fable.budget.budget` on the nominal robot: the inverse-dynamics torque of the
reference in free swing (fraction of the time above each limit, RMS, peak, damping's share; per leg) and
the RMSE after `--rmse-start` s of an ideal tracker held to each limit, in the air and on the floor.
Prints a markdown table and writes the JSON.

    python scripts/torque_budget.py --out docs/fidelity/torque_budget.json            # the committed winners + Table 1
    python scripts/torque_budget.py runs/my_run --duration 60                            # one run's best genome
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import mjx_fable  # noqa: F401

import jax.numpy as jnp
import numpy as np

from mjx_fable import budget, genome, robot

sys.path.insert(0, str(Path(__file__).resolve().parent))
import fidelity_matrix  # noqa: E402  (the committed winners and the paper's Table 1 genomes)


def _genomes(sources: list[str], n_random: int = 0, evolved: Path | None = None) -> list[tuple[str, dict]]:
    extra = [] if evolved is None else [(n, p) for n, _, p in fidelity_matrix.evolved_genomes(evolved)]
    if not sources:
        return [(n, p) for n, _, p in fidelity_matrix.load_genomes(n_random, 0)] + extra
    out = []
    for src in sources:
        path = Path(src)
        if path.is_dir() and (path / "select" / "winners.json").is_file():  # a reproduce folder
            w = json.loads((path / "select" / "winners.json").read_text())["winners"][0]
            rec = json.loads((path / "evolution" / "adapt_in_evo" / "best_genome.json").read_text())
            out += [(f"{path.name}:adapt_after_evo", dict(w["params"])),
                    (f"{path.name}:adapt_in_evo", {**rec["runs"][0]["params"], **rec["pid"]})]
            continue
        if path.is_dir():
            path = path / "best_genome.json"
        rec = json.loads(path.read_text())
        best = max(rec["runs"], key=lambda r: r["distance_m"] or 0.0)
        out.append((str(path.parent.name), {**best["params"], **rec.get("pid", {})}))
    return out + extra


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sources", nargs="*", help="best_genome.json, run or reproduce folders (default: the committed winners)")
    ap.add_argument("--duration", type=float, default=60.0, help="s of reference (the base test's 60 s)")
    ap.add_argument("--rmse-start", type=float, default=20.0, help="s, start of the floor's RMSE window")
    ap.add_argument("--damping", type=float, default=robot.NOMINAL_DAMPING, help="hip damping, N m s/rad")
    ap.add_argument("--random", type=int, default=0, help="add fidelity_matrix's random generation-0 genomes (its seed 0)")
    ap.add_argument("--evolved", type=Path, default=None, help="add each run's best genome of a reproduce folder")
    ap.add_argument("--out", type=Path, default=None, help="JSON output")
    a = ap.parse_args()
    cfg = robot.RobotConfig()
    limits = {"motor": robot.MOTOR_LIMIT, "gazebo_4x": 4 * robot.MOTOR_LIMIT, "none": math.inf}
    g17 = genome.genome_spec(evolve_pid=True)
    doc = {"robot": dataclasses.asdict(cfg), "duration_s": a.duration, "genomes": {}}
    print("| genome | > 1.56 N m (swing, legs) | RMS (N m) | damping RMS | peak | floor 1.56 air | floor 1.56 floor | "
          "floor 6.24 air | floor none air | flips on the floor (1.56 / 6.24 / none) |")
    print("|---|---|---|---|---|---:|---:|---:|---:|---|")
    for name, params in _genomes(a.sources, a.random, a.evolved):
        x = jnp.asarray(genome.from_dict(g17, params), jnp.float32)
        c, _ = genome.decode(g17, x, fixed_pid=genome.FIXED_PID, coupling=5.0, gamma=4.0)
        b = budget.budget(cfg, c, a.duration, a.rmse_start, limits, damping=a.damping)
        doc["genomes"][name] = b
        sw, fl = b["swing"], b["floor"]
        f = lambda v, d=2: " ".join(f"{x:.{d}f}" for x in v)  # noqa: E731
        print(f"| {name} | {f([100 * v for v in sw['above']['motor']], 0)} % | {f(sw['rms'])} | {f(sw['damping_rms'])} | "
              f"{f(sw['peak'], 1)} | {fl['swing']['motor']['rmse']:.3f} | {fl['stance']['motor']['rmse']:.3f} | "
              f"{fl['swing']['gazebo_4x']['rmse']:.3f} | {fl['swing']['none']['rmse']:.4f} | "
              f"{' / '.join('yes' if fl['stance'][k]['fallen'] else 'no' for k in limits)} |", flush=True)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(doc, indent=1, default=float))
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
