"""The old import paths of moved modules, kept for one release (issue 19, docs/architecture.md).

`MOVED` maps each old module name (under `mjx_fable`) to its new home. The old file is a shim of three
lines that imports the new module and hands it to `alias`: the old name then *is* the new module (one
object, so attributes, monkeypatching and `isinstance` checks agree), and the import warns with a
DeprecationWarning naming the new path. Nothing in the package imports a shim (tests/test_architecture.py);
the API reference leaves them out (tests/test_docs.py). The next release deletes the shims and this table.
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
