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


def moved_name(module: str, name: str, home: ModuleType):
    """`name` of `module` (which no longer defines it) from its new home `home`, with a DeprecationWarning;
    AttributeError for a name that never moved (what a module without `__getattr__` raises)."""
    new = MOVED_NAMES.get(module.removeprefix("mjx_fable."), {}).get(name)
    if new is None:
        raise AttributeError(f"module {module!r} has no attribute {name!r}")
    where, _, attr = new.rpartition(".")
    if home.__name__ != f"mjx_fable.{where}":
        raise AttributeError(f"{module}.{name}: moved to mjx_fable.{new}, not into {home.__name__}")
    warnings.warn(f"{module}.{name} moved to mjx_fable.{new}; use that (the old name goes in the next release)",
                  DeprecationWarning, stacklevel=3)
    return getattr(home, attr)
