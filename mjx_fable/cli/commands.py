"""What each command of `mjx-fable` does: `evolve | evaluate | reproduce | render | bench | compare`,
one module each in this package (`compare` beside `reproduce`).

`mjx_fable.cli` parses the command line and imports this module only for the command that runs (it
loads the whole stack: jax, MuJoCo, pandas, matplotlib), so that `--help` and argument errors answer at
once. Each `cmd_*` takes the parsed arguments and returns the exit status; input errors are raised
(ConfigError, FileError) and printed by the CLI as one line. The commands parse and print: what they
run lives in the rooms below, under public names.
"""

from __future__ import annotations

from mjx_fable import bench, cache, cluster, files, physics
from mjx_fable.cli import evaluate_cmd, evolve_cmd, render_cmd, study_cmd


def cmd_bench(args) -> int:
    return bench.main(args)


COMMANDS = {"evolve": evolve_cmd.cmd_evolve, "evaluate": evaluate_cmd.cmd_evaluate, "reproduce": study_cmd.cmd_reproduce,
            "render": render_cmd.cmd_render, "bench": cmd_bench, "compare": study_cmd.cmd_compare}
# Over a cluster (mjx_fable.cluster), every process runs `evolve` (each its share of every generation);
# of these, process 0 runs the command and the others serve its shared calls (the tests' rollouts, the
# study's evolution): their stages read and write the folder, which only process 0 has.
LED = ("evaluate", "reproduce")


def run(args) -> int:
    """Run the command `args.command` (mjx_fable.cli's parse): the environment it reads is checked first
    (MJX_FABLE_FAULT, the native physics' variables), then the compilation cache is turned on (unless
    --no-cache), then the command runs (a command with the cluster options has joined its cluster
    before this module was imported: mjx_fable.cli.main, `join_cluster`)."""
    files.fault_spec()
    physics.check_environment()
    if not args.no_cache:
        cache.enable(args.cache_dir)
    cl = cluster.current()
    if cl.active and args.command in LED:
        if not cl.writer:
            return cluster.serve(cl)
        with cluster.lead(cl):
            return COMMANDS[args.command](args)
    return COMMANDS[args.command](args)
