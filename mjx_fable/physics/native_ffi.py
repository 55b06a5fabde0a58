"""The native backend's control step as an XLA FFI handler: native_ffi.cc, built on first use.

`jax.pure_callback` costs about 100 us per call on a 2-core VM whatever its work (`mjx-fable bench
--part crossing`, BENCHMARKS.md "The native crossing"): JAX copies every operand into a new jax.Array
before the Python function sees it. The handler in native_ffi.cc does the Python host function's work
(native.Stepper.step_words) in C++ on the buffers XLA hands it, so a control step goes from XLA to
MuJoCo and back without Python.

`library()` compiles native_ffi.cc once per machine and version set with the C++ compiler (`$CXX`, else
c++) against jaxlib's FFI headers and the mujoco package's own libmujoco, into
`$MJX_FABLE_FFI_DIR` (default ~/.cache/mjx_fable/ffi), loads it and registers the handler with XLA as
`TARGET`. Where that fails (no compiler, no headers, a build error) or `MJX_FABLE_NATIVE_FFI=0`, it
returns None and `reason()` says why: the native backend then crosses through `jax.pure_callback` with
the same results. `open_stepper` opens the handler's copy of a native.Stepper's model under a key
derived from the model's bytes, indices, substeps and thread count, so a compiled program (which names
the key) finds the same physics in any process that built the same Stepper.
"""

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import mujoco
import numpy as np

TARGET = "mjx_fable_native_step"
SOURCE = Path(__file__).with_name("native_ffi.cc")


def _libmujoco() -> Path | None:
    """The libmujoco shared library of the mujoco package in use (the one already loaded)."""
    found = sorted(Path(mujoco.__file__).parent.glob("libmujoco.so*"))
    return found[0] if found else None


def _build_dir() -> Path:
    env = os.environ.get("MJX_FABLE_FFI_DIR")
    return Path(env) if env else Path.home() / ".cache" / "mjx_fable" / "ffi"


@functools.cache
def _load() -> tuple[ctypes.CDLL | None, str]:
    """(the loaded, registered library, "") or (None, why not)."""
    if os.environ.get("MJX_FABLE_NATIVE_FFI", "1").strip().lower() in ("0", "false", "no", "off"):
        return None, "MJX_FABLE_NATIVE_FFI=0"
    lib_mj = _libmujoco()
    if lib_mj is None:
        return None, f"no libmujoco.so beside {mujoco.__file__}"
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not cxx:
        return None, "no C++ compiler (set CXX)"
    include_jax = Path(jax.ffi.include_dir())
    include_mj = Path(mujoco.__file__).parent / "include"
    src = SOURCE.read_bytes()
    tag = hashlib.sha256(b"\0".join([src, jax.__version__.encode(), mujoco.__version__.encode(),
                                     str(lib_mj).encode(), cxx.encode(), sys.platform.encode()])).hexdigest()[:16]
    out = _build_dir() / f"native_ffi_{tag}.so"
    if not out.is_file():
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
                part = Path(tmp) / out.name
                cmd = [cxx, "-O2", "-std=c++17", "-shared", "-fPIC", "-ffp-contract=off", "-w",
                       f"-I{include_jax}", f"-I{include_mj}", str(SOURCE), "-o", str(part),
                       f"-L{lib_mj.parent}", f"-l:{lib_mj.name}", f"-Wl,-rpath,{lib_mj.parent}", "-lpthread"]
                res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
                if res.returncode != 0:
                    return None, f"building {SOURCE.name} failed: {res.stderr.strip()[-500:]}"
                os.replace(part, out)  # atomic: a concurrent build of the same tag writes the same file
        except (OSError, subprocess.SubprocessError) as e:
            return None, f"building {SOURCE.name} failed: {e}"
    try:
        lib = ctypes.CDLL(str(out))
        lib.mjx_fable_native_open.restype = ctypes.c_int
        lib.mjx_fable_native_open.argtypes = [ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
                                              ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_int]
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.MjxFableNativeStep), platform="cpu")
    except (OSError, AttributeError, ValueError) as e:
        return None, f"loading {out} failed: {e}"
    return lib, ""


def library() -> ctypes.CDLL | None:
    """The handler's library, built and registered, or None (`reason()` says why)."""
    return _load()[0]


def reason() -> str:
    """Why `library()` is None ("" when it is not)."""
    return _load()[1]


def stepper_key(m: mujoco.MjModel, hip_dof, friction_geoms, substeps: int, threads: int) -> int:
    """A 63-bit key of everything the handler's stepper holds: the model's bytes, the indices, substeps
    and threads."""
    buf = np.empty(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    h = hashlib.sha256(buf.tobytes())
    for a in (np.asarray(hip_dof, np.int32), np.asarray(friction_geoms, np.int32), np.array([substeps, threads], np.int32)):
        h.update(a.tobytes())
    return int.from_bytes(h.digest()[:8], "little") >> 1


def open_stepper(m: mujoco.MjModel, hip_dof, friction_geoms, substeps: int, threads: int) -> int | None:
    """Open the handler's stepper of this model (a copy: `m` may go) and return its key, or None
    without the library."""
    lib = library()
    if lib is None:
        return None
    key = stepper_key(m, hip_dof, friction_geoms, substeps, threads)
    hip = np.ascontiguousarray(hip_dof, np.int32)
    geoms = np.ascontiguousarray(friction_geoms, np.int32)
    rc = lib.mjx_fable_native_open(key, m._address, hip.ctypes.data, hip.size, geoms.ctypes.data, geoms.size,
                                   int(substeps), int(threads))
    if rc != 0:
        raise RuntimeError(f"{SOURCE.name}: opening the native stepper failed ({rc})")
    return key


def step_call(key: int, words: jax.Array, n_u: int, width: int, n_out: int) -> jax.Array:
    """The handler on `words` (n_in,) uint32 -> (n_out,) uint32 (native.step's words; vmapped, the
    handler sees the batch as leading axes)."""
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((n_out,), np.uint32), vmap_method="broadcast_all")
    return call(words, key=np.int64(key), n_u=np.int64(n_u), width=np.int64(width))
