"""The old import paths of moved modules and names, kept for one release (issue 19, docs/architecture.md).

`MOVED` maps each old module name (under `mjx_fable`) to its new home. The old file is a shim of three
lines that imports the new module and hands it to `alias`: the old name then *is* the new module (one
object, so attributes, monkeypatching and `isinstance` checks agree), and the import warns with a
DeprecationWarning naming the new path. Nothing in the package imports a shim (tests/test_architecture.py);
the API reference leaves them out (tests/test_docs.py).

`MOVED_NAMES` maps names that left a module which stays (`robot.resolve_backend` is `physics.resolve`
now) to their new homes; the old module's `__getattr__` (PEP 562) hands them out through `moved_name`,
with the same warning. The next release deletes the shims, the `__getattr__`s and these tables.
"""

import sys
import warnings
from types import ModuleType

MOVED = {
    "cpg": "control.cpg",
    "pid": "control.pid",
    "lwpr": "control.lwpr",
    "cerebellum": "control.cerebellum",
    "controller": "control",
    "native": "physics.native",
    "reproduce": "study.reproduce",
    "stats": "study.stats",
    "report": "study.report",
    "bench_settings": "bench",  # split over bench.settings, .warm_start, .backends, .sweep (MOVED_NAMES)
}

MOVED_NAMES = {
    "robot": {
        "BACKENDS": "physics.BACKENDS",
        "resolve_backend": "physics.resolve",
        "stage_backend": "physics.choose",
        "NATIVE_BATCH_PER_THREAD": "physics.NATIVE_BATCH_PER_THREAD",
        "native_max_batch": "physics.native_max_batch",
        "on_host": "physics.on_host",
        "physics_device": "physics.device",
        "to_physics_device": "physics.to_device",
    },
    # The one-module bench (a package now) and its settings companion, name by name.
    "bench": {
        "SCHEMA": "bench.common.SCHEMA", "metadata": "bench.common.metadata", "Setup": "bench.common.Setup",
        "make_setup": "bench.common.make_setup", "_base_config": "bench.common.base_config",
        "_median": "bench.common.median", "_wall_stats": "bench.common.wall_stats", "_timed": "bench.common.timed",
        "_compile": "bench.common.compile_timed", "_versions": "bench.common.versions",
        "_cpu_model": "bench.common.cpu_model", "_gpu_name": "bench.common.gpu_name",
        "_fmt": "bench.common.fmt", "_fmt_rate": "bench.common.fmt_rate", "_parse_batches": "bench.common.parse_batches",
        "OPEN_LOOP_AMPLITUDE": "bench.throughput.OPEN_LOOP_AMPLITUDE", "OPEN_LOOP_HZ": "bench.throughput.OPEN_LOOP_HZ",
        "NATIVE_CHUNK_DOUBLES": "bench.throughput.NATIVE_CHUNK_DOUBLES",
        "bench_rollout": "bench.throughput.bench_rollout", "bench_mjx_step": "bench.throughput.bench_mjx_step",
        "bench_native": "bench.throughput.bench_native", "bench_generation": "bench.throughput.bench_generation",
        "render_table": "bench.throughput.render_table", "markdown_table": "bench.throughput.markdown_table",
    },
    "bench_settings": {
        "SETTINGS": "bench.settings.SETTINGS", "constraint_counts": "bench.settings.constraint_counts",
        "run_settings": "bench.settings.run_settings", "settings_markdown": "bench.settings.settings_markdown",
        "run_warm_start": "bench.warm_start.run_warm_start",
        "warm_start_markdown": "bench.warm_start.warm_start_markdown",
        "run_backends": "bench.backends.run_backends", "backends_markdown": "bench.backends.backends_markdown",
        "run_sweep": "bench.sweep.run_sweep", "sweep_markdown": "bench.sweep.sweep_markdown",
    },
}


def alias(old: str, new: ModuleType) -> None:
    """Make the module being imported as `old` be `new` (from the shim's body), with a DeprecationWarning
    pointing at the import of the old path."""
    expected = "mjx_fable." + MOVED[old.removeprefix("mjx_fable.")]
    if new.__name__ != expected:
        raise ImportError(f"{old}: its shim imports {new.__name__}, but MOVED says {expected}")
    warnings.warn(f"{old} moved to {new.__name__}; import it from there (the old path goes in the next release)",
                  DeprecationWarning, stacklevel=3)
    sys.modules[old] = new


def warn_moved(old: str) -> None:
    """The DeprecationWarning of importing `old`, a module whose names went to several new ones (its
    shim hands them out with `moved_name`)."""
    warnings.warn(f"{old} moved to mjx_fable.{MOVED[old.removeprefix('mjx_fable.')]}; import the names from "
                  "their new modules (the old path goes in the next release)", DeprecationWarning, stacklevel=3)


def moved_name(module: str, name: str, *homes: ModuleType):
    """`name` of `module` (which no longer defines it) from its new home among `homes`, with a
    DeprecationWarning; AttributeError for a name that never moved (what a module without `__getattr__`
    raises)."""
    new = MOVED_NAMES.get(module.removeprefix("mjx_fable."), {}).get(name)
    if new is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    where, _, attr = new.rpartition(".")
    home = next((h for h in homes if h.__name__ == f"mjx_fable.{where}"), None)
    if home is None:
        raise AttributeError(f"{module}.{name}: moved to mjx_fable.{new}, which {module} does not import")
    warnings.warn(f"{module}.{name} moved to mjx_fable.{new}; use that (the old name goes in the next release)",
                  DeprecationWarning, stacklevel=3)
    return getattr(home, attr)
