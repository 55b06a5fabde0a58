"""JAX's persistent compilation cache for mjx_fable's commands and tests (warm starts).

Compiling a generation or an evaluation takes 30-90 s on a CPU (9-16 s on a GPU), most of it in XLA.
With the cache on, a second identical program (the same command again, a resumed run, a test that
compiles what another test compiled) loads the compiled executable from disk instead. The cache key is
JAX's own (the program, the jax/jaxlib versions, the device and the XLA flags), so a stale entry is
never used for another program; tracing and lowering are not cached and still cost their share.

Location: `$MJX_FABLE_CACHE_DIR`, else `$XDG_CACHE_HOME/mjx_fable/jax`, else `~/.cache/mjx_fable/jax`.
Off: `MJX_FABLE_NO_CACHE=1` or the CLI's `--no-cache`.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Callable

import jax


def default_dir() -> Path:
    """Where the cache lives unless told otherwise (see the module docstring)."""
    if os.environ.get("MJX_FABLE_CACHE_DIR"):
        return Path(os.environ["MJX_FABLE_CACHE_DIR"])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "mjx_fable" / "jax"


def _warn(message: str) -> None:
    print(f"mjx-fable: warning: {message}", file=sys.stderr)


def enable(path: str | Path | None = None, warn: Callable[[str], None] = _warn) -> Path | None:
    """Turn the persistent cache on at `path` (default `default_dir()`); returns the folder, or None when
    `MJX_FABLE_NO_CACHE` is set or the folder cannot be created or written (then `warn` says so, and
    the run just compiles)."""
    if os.environ.get("MJX_FABLE_NO_CACHE", "") not in ("", "0"):
        return None
    folder = Path(path) if path is not None else default_dir()
    probe = folder / f".mjx_fable_cache_probe_{os.getpid()}"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe.write_bytes(b"ok")
        probe.unlink()
    except OSError as e:
        why = "is not a folder" if folder.exists() and not folder.is_dir() else (e.strerror or type(e).__name__)
        warn(f"compilation cache {folder}: {why}; running without the cache (every program compiles)")
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Cache every program: mjx_fable's small ones (a 0.2 s test rollout) still take seconds to compile.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
