"""Command line: `mjx-fable evolve | evaluate | reproduce | render | bench | compare`.

Every command runs with no arguments on the embedded default config (the paper's adapt-after-evo
protocol); `--config FILE` and `section.key=value` overrides change it. Errors in the input (config
keys, bounds, files) are printed as one line naming the problem, with exit status 2; a Ctrl-C as one
line saying what it left, with exit status 130.

This module is light on purpose: it parses the arguments and only then imports `mjx_fable.cli.commands`
(jax, MuJoCo, pandas: seconds), so `--help` and a mistyped option answer at once; each command's
module in this package (`evolve_cmd`, `evaluate_cmd`, `study_cmd`, `render_cmd`) prints what the rooms
below compute. The few facts the parser shows (the scales, the nominal damping, the bench parts) are
copies of their owners' (`study_config.SCALES`, `robot.NOMINAL_DAMPING`, `bench.PARTS`);
tests/test_cli_output.py checks they agree. The study's stages are not copied (a new study test adds
one): `--redo`/`--until` with a name that is none of them is refused with the list.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import traceback
from pathlib import Path

from mjx_fable.errors import EXIT_PEER_LOST, ClusterError, ConfigError, FileError, PeerLost

SCALES = ("paper", "quick")
NOMINAL_DAMPING = 0.15  # N m s/rad
BENCH_PARTS = ("throughput", "settings", "warm-start", "backends", "sweep", "crossing", "controller")


def _path(text: str) -> Path:
    """A path argument; an empty one (`--out ''`) would be the current folder, so it is refused."""
    if not text.strip():
        raise argparse.ArgumentTypeError("an empty path (name a file or folder)")
    return Path(text)


def cluster_options(sp) -> None:
    """One run over several processes (mjx_fable.cluster, jax.distributed; docs/cluster.md)."""
    g = sp.add_argument_group("across processes and hosts (jax.distributed; start the same command in each)")
    g.add_argument("--distributed", action="store_true",
                   help="join the cluster the launcher describes (SLURM, Open MPI: jax's auto-detection)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="process 0's address (explicit cluster)")
    g.add_argument("--num-processes", type=int, default=None, metavar="N", help="processes in the run (explicit cluster)")
    g.add_argument("--process-id", type=int, default=None, metavar="I", help="this process, 0..N-1; 0 writes the files")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mjx-fable", description=__doc__.splitlines()[0])
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent compilation cache (warm starts; see mjx_fable.cache)")
    p.add_argument("--cache-dir", type=_path, default=None,
                   help="compilation cache folder (default: $MJX_FABLE_CACHE_DIR or ~/.cache/mjx_fable/jax)")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, config_help: str, overrides_help: str):
        sp.add_argument("--config", type=_path, default=None, help=config_help)
        sp.add_argument("overrides", nargs="*", help=overrides_help)

    run_config = ("YAML config (default: the config.yaml saved beside the genome, i.e. the run's own; the embedded "
                  "paper config only for a genome file without one)")

    ev = sub.add_parser("evolve", help="evolve a gait with CMA-ES (default: the paper's adapt-after-evo run)")
    common(ev, "YAML config or sweep file (default: the embedded paper config; with --resume the run's saved one)",
           "section.key=value overrides, e.g. evolve.generations=4 evolve.population=20")
    ev.add_argument("--out", type=_path, default=None, help="run folder (default: runs/<name>_<time>)")
    ev.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    cluster_options(ev)

    ea = sub.add_parser("evaluate", help="evaluate a saved genome on a grid of robot variants")
    ea.add_argument("genome", type=_path, help="best_genome.json, or the run folder holding it")
    common(ea, run_config, "section.key=value overrides of the run's config, e.g. rollout.duration=20 "
           "robot.backend=mjx; with --experiment also the study's, e.g. study.grid_robots=5 study.grid_repeats=2")
    # (None: not given; the defaults below are applied by the command, which refuses these with --experiment)
    ea.add_argument("--damping", default=None, help=f"hip damping per robot, comma-separated (N m s/rad, in [0, 10]; "
                    f"default {NOMINAL_DAMPING}, the nominal robot)")
    ea.add_argument("--noise", default=None, help="encoder noise per robot (fraction), one or one per robot (default 0)")
    ea.add_argument("--friction", default=None, help="ground frictions, comma-separated (every robot meets each; "
                    "default 1)")
    ea.add_argument("--repeats", type=int, default=None, help="repetitions with fresh noise draws (default 1)")
    ea.add_argument("--run", type=int, default=None, help="which run of a multi-run file (default: the best)")
    ea.add_argument("--seed", type=int, default=0, help="key of the repeats' encoder-noise draws (default 0)")
    ea.add_argument("--json", type=_path, default=None, help="also write the results to this JSON file")
    ea.add_argument("--x64", action="store_true",
                    help="evaluate in float64: results do not depend on the batch (float32 ones do, chaotically)")
    ea.add_argument("--experiment", default=None, choices=["base", "grid", "dynamic"],
                    help="run one of the paper's tests instead (with the cerebellum; study.key=value sets it, "
                         "e.g. study.grid_robots=15): base = nominal robot, grid = robots x frictions, "
                         "dynamic = friction 1 -> 0 -> 0.5")
    ea.add_argument("--csv", type=_path, default=None, help="with --experiment: write the per-rollout table to this CSV (controller: "
                    "ARM/runR, the genome's arm or run folder and its run, tested with the cerebellum; friction: the "
                    "coefficient, or the schedule as t:mu,...)")
    ea.add_argument("--scale", default=None, choices=list(SCALES),
                    help="with --experiment: paper (default) runs the paper's test sizes (minutes to hours on a CPU); "
                         "quick the study's quick ones (seconds); study.key=value overrides beat both (a duration "
                         "alone scales its window and friction switches)")
    ea.add_argument("--force", action="store_true",
                    help="let --json/--csv replace an existing file of a run or study (refused otherwise)")
    cluster_options(ea)

    rp = sub.add_parser("reproduce", help="the paper's whole protocol: evolutions, tests, statistics, figures, report")
    rp.add_argument("--out", type=_path, default=None, help="output folder (default runs/reproduce_<scale>_<time>); an existing one continues")
    rp.add_argument("--scale", default=None, choices=list(SCALES),
                    help="paper (default): the paper's budgets; quick: the same code path in minutes on a CPU, its "
                         "sizes applied on top of --config's (only overrides beat them); an existing study "
                         "continues at its own scale")
    rp.add_argument("--config", type=_path, default=None, help="a sweep file with the arms adapt_after_evo/adapt_in_evo and a study section")
    rp.add_argument("--redo", default=None, help="rerun this stage and every later one (evolve, select, budget, the "
                    "tests, stats, figures, videos, report; an unknown name is refused with the list)")
    rp.add_argument("--until", default=None, help="stop after this stage (e.g. simulate on a GPU, analyse elsewhere; "
                    "stages as for --redo)")
    rp.add_argument("--x64", action="store_true", help="run the tests after evolution in float64")
    rp.add_argument("overrides", nargs="*", help="overrides: study.grid_robots=30, evolve.n_runs=8, arms.adapt_in_evo.evolve.seed=1")
    cluster_options(rp)

    rd = sub.add_parser("render", help="a video of a gait (a saved genome evaluated now, or a reproduce trace replayed)")
    rd.add_argument("source", type=_path, help="run folder or best_genome.json (evaluated), or a reproduce traces.npz (replayed)")
    common(rd, run_config, "section.key=value overrides of the run's config, e.g. robot.backend=mjx "
           "cerebellum.max_rfs=32 (--seconds, --controller and --friction set the rollout)")
    rd.add_argument("--trace", default=None, help="with a traces.npz: the trace to replay (its names are listed if omitted)")
    rd.add_argument("--controller", default=None, choices=["pid", "pid+cerebellum"],
                    help="controller of the evaluated rollout (default: the run's own)")
    rd.add_argument("--damping", type=float, default=NOMINAL_DAMPING, help="hip damping (N m s/rad, in [0, 10])")
    rd.add_argument("--noise", type=float, default=0.0, help="encoder noise (fraction)")
    rd.add_argument("--friction", default="1.0", help="a coefficient, or a schedule t:mu,... (e.g. 0:1,50:0,100:0.5)")
    rd.add_argument("--seconds", type=float, default=10.0, help="length of the evaluated rollout and the video")
    rd.add_argument("--fps", type=float, default=25.0, help="frames per second (one per trace record, real time)")
    rd.add_argument("--size", default="640x480", help="WIDTHxHEIGHT in pixels")
    rd.add_argument("--run", type=int, default=None, help="which run of a multi-run file (default: the best)")
    rd.add_argument("--seed", type=int, default=0, help="encoder-noise key")
    rd.add_argument("--out", type=_path, default="gait.mp4", help="output video: .mp4 (H.264, every frame) or .gif (kept small: at "
                    "most 12.5 frames/s, every k-th frame in real time, one 64-colour palette; ~0.2 MB for 2 s at 640x480)")
    rd.add_argument("--force", action="store_true", help="let --out replace an existing file of a run or study")

    be = sub.add_parser("bench", help="throughput benchmark: rollout vs bare mjx.step vs native MuJoCo")
    be.add_argument("--batches", default="1,10,64,256", help="batch sizes, comma-separated")
    be.add_argument("--steps", type=int, default=200, help="control steps per timed rollout")
    be.add_argument("--out", type=_path, default="bench.json", help="JSON output path")
    be.add_argument("--repeats", type=int, default=3, help="timed calls per measurement (median reported)")
    be.add_argument("--skip", default="", help="parts to leave out, comma-separated: rollout,mjx_step,native,generation")
    be.add_argument("--native-threads", type=int, default=None, help="native MuJoCo threads (default: MJX_FABLE_NATIVE_THREADS, else the cores this process may use)")
    be.add_argument("--gen-population", type=int, default=10,
                    help="population of the timed evolve.make_generation call (0: skip it)")
    be.add_argument("--seed", type=int, default=0, help="key of the benchmarked genomes and noise draws (default 0)")
    be.add_argument("--show", default=None, help="print the table of a saved bench JSON and run nothing")
    be.add_argument("--markdown", action="store_true", help="print the table as markdown (for BENCHMARKS.md)")
    be.add_argument("--part", default="throughput",
                    choices=[*BENCH_PARTS, "all"],
                    help="throughput (default): rollout vs bare mjx.step vs native per batch; settings: the physics "
                         "settings table (first batch = throughput batch, the others latency); warm-start: cold vs "
                         "warm compile in two fresh processes; backends: robot.backend=mjx vs native per batch; sweep: "
                         "the paper's two-arm sweep at --seeds per arm on each of --backends; crossing: what a native "
                         "control step pays beyond the physics, by FFI handler and by callback (try --batches "
                         "1,10,64); controller: PID + cerebellum against PID alone per control step, alternately in "
                         "one process (try --batches 10,64 robot.backend=native); all: every "
                         "part, each into OUT_<part>.json")
    be.add_argument("--settings", default=None, help="with --part settings: indices into bench_settings.SETTINGS")
    be.add_argument("--controller", default=None, choices=["pid", "pid+cerebellum"],
                    help="with --part settings: the rollout's controller (default pid+cerebellum)")
    be.add_argument("--seeds", default=None, help="with --part sweep: seeds per arm, comma-separated (default 1,10,100)")
    be.add_argument("--backends", default=None, help="with --part sweep: physics backends to time (default mjx,native)")
    be.add_argument("--horizon", type=float, default=None, help="with --part sweep: seconds per evaluation (default 12)")
    be.add_argument("--generations", type=int, default=None, help="with --part sweep: generations timed, >= 2 (default 2)")
    be.add_argument("--force", action="store_true", help="let --out replace an existing file of a run or study")
    be.add_argument("overrides", nargs="*", help="config overrides for the benchmarked robot, e.g. robot.cone=pyramidal")

    cp = sub.add_parser("compare", help="the winners of several reproduce folders side by side, test by test")
    cp.add_argument("studies", nargs="+", help="reproduce folders, each FOLDER or FOLDER=LABEL (at least two)")
    cp.add_argument("--out", type=_path, default="compare", help="output folder: compare.md, compare.json, runs.csv, figures/")
    cp.add_argument("--force", action="store_true", help="let --out replace a comparison inside a run or study folder")
    return p


# A `section.key=value` override (or a top-level `key=value`, e.g. name=x; `arms.NAME.section.key=value`).


_OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*(\.[A-Za-z0-9_-]+)*=")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line, with `section.key=value` overrides anywhere after the command (argparse takes
    only the ones right after the positional arguments; the rest come back unrecognised and join them,
    in order). Anything else unrecognised is argparse's usual error."""
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    bad = [a for a in rest if not _OVERRIDE.match(a)]
    if bad:
        parser.error(f"unrecognized arguments: {' '.join(bad)}")
    if rest:
        args.overrides = [*args.overrides, *rest]
    return args


# How a command over a cluster continues after one of its processes was lost ("{n}": the processes; the
# line that says so: mjx_fable.cluster's watchdog, or a PeerLost here). Evolve's is cluster.RESUME_HINT.
RESUME = {
    "evolve": "resume the run with --resume and {n} processes (its last checkpoint is kept)",
    "reproduce": "rerun the same command with {n} processes: it continues from the stages done and the evolution's "
                 "last checkpoint",
    "evaluate": "rerun it (nothing was written)",
}

# What a Ctrl-C leaves, per command (the line printed instead of a traceback; exit status 130).
INTERRUPTED = {
    "evolve": "--resume continues from the last checkpoint (`mjx-fable evolve --out OUT --resume`)",
    "reproduce": "the stages done are kept and the evolution is checkpointed; the same `mjx-fable reproduce --out OUT` "
                 "continues",
    "bench": "the measurements finished so far are in --out's JSON",
    "compare": "rerun it (with --force over the partly written folder)",
}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        status = _main(args)
    except BaseException:
        _stand_down()
        if _other_process():
            traceback.print_exc()
            _leave(1)
        raise
    if status:
        _stand_down()
    if _other_process():
        _leave(status)
    return status


def _stand_down() -> None:
    """A command over a cluster that ends on an error (its line printed, or process 0's stop received):
    the watchdog stays quiet while the processes go (mjx_fable.cluster.stand_down)."""
    if "mjx_fable.cluster" in sys.modules:
        sys.modules["mjx_fable.cluster"].stand_down()


def _other_process() -> bool:
    """Whether this is a cluster's process other than 0 (mjx_fable.cluster)."""
    cl = sys.modules.get("mjx_fable.cluster")
    return cl is not None and cl.current().active and not cl.current().writer


def _leave(status: int) -> None:
    """A cluster's process other than 0 ends without jax.distributed's shutdown, which aborts it (with a
    page of C++ log) once process 0 has gone; its error line, if any, is printed already."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def _main(args) -> int:
    try:
        join_cluster(args)
        # The heavy stack (jax, MuJoCo, pandas, matplotlib) loads here, for the command that runs: the
        # parser above answers --help and argument errors at once (docs/architecture.md, rule 3's exception).
        from mjx_fable.cli import commands

        status = commands.run(args)
        if status == 0 and "mjx_fable.cluster" in sys.modules:  # a run over several processes: all end together
            sys.modules["mjx_fable.cluster"].finish(status)
        return status
    except PeerLost as e:
        n = getattr(args, "num_processes", None) or "the same number of"
        print(f"mjx-fable {args.command}: error: {e}; {RESUME[args.command].format(n=n)}", file=sys.stderr)
        return EXIT_PEER_LOST
    except (ConfigError, FileError, FileNotFoundError, FileExistsError, ClusterError) as e:
        print(f"mjx-fable {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mjx-fable {args.command}: interrupted; {INTERRUPTED.get(args.command, 'nothing was written')}",
              file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - only out-of-memory is turned into a line; the rest is re-raised
        if not _out_of_memory(e):
            raise
        print(f"mjx-fable {args.command}: error: out of memory ({_first_line(e)}); lower {_to_lower(args)}", file=sys.stderr)
        return 2


def join_cluster(args) -> None:
    """A command given the cluster options joins its cluster (mjx_fable.cluster.initialize) before the
    rest of the stack is imported: some modules make JAX arrays at import, and jax.distributed must start
    before the first one."""
    keys = ("coordinator", "num_processes", "process_id")
    if getattr(args, "distributed", False) or any(getattr(args, k, None) is not None for k in keys):
        from mjx_fable import cluster

        cluster.initialize(args.coordinator, args.num_processes, args.process_id, auto=args.distributed,
                           resume_hint=RESUME[args.command])


def _out_of_memory(e: BaseException) -> bool:
    """numpy's MemoryError, or XLA's RESOURCE_EXHAUSTED (jax's JaxRuntimeError / XlaRuntimeError): what the
    memory estimate (mjx_fable.memory) did not foresee."""
    if isinstance(e, MemoryError):
        return True
    return type(e).__name__ in ("JaxRuntimeError", "XlaRuntimeError") and "RESOURCE_EXHAUSTED" in str(e)


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0]}" if text else type(e).__name__


def _to_lower(args) -> str:
    """The options that size what a command allocates, for an out-of-memory line."""
    if args.command == "evolve":
        return "evolve.population (or evolve.n_runs, the variants)"
    if args.command == "evaluate":
        if getattr(args, "experiment", None):
            return "study.max_batch (or the test's sizes, e.g. study.grid_robots, study.grid_repeats)"
        return "--repeats (or the robots and frictions: --damping, --noise, --friction)"
    if args.command == "reproduce":
        return "study.max_batch, evolve.population or the tests' sizes (study.grid_robots, study.grid_repeats)"
    if args.command == "render":
        return "--seconds, --fps or --size"
    return "--batches"


if __name__ == "__main__":
    sys.exit(main())
