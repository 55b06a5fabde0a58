"""mjx_fable: the Massi et al. (2019) Fable quadruped study, vectorised in JAX/MJX.

Library API (see README):

    from mjx_fable import config, problem as problem_lib
    cfg = config.load("configs/quick.yaml")
    problem = problem_lib.build_problem(cfg)               # robot, variants, jitted evaluator
    metrics, trace = problem.evaluate(problem.model, problem.variants, params, key)
"""

import contextlib
import importlib.abc
import importlib.machinery
import importlib.metadata
import io
import os
import sys

# jaxlib 0.10.2's XLA:CPU hands some reductions to YNNPACK and miscompiles a vmapped matrix-vector
# product followed by a reduction once the batch is large enough (jax-ml/jax#39103; seen here as wrong
# float32 LWPR predictions from the 512th input of a vmapped batch on). The flag routes reductions back
# to XLA's own emitter. It acts only if set before the first computation, hence here, before anything
# of this package touches jax; other jaxlib versions do not know the flag and do not get it.
_YNN_OFF = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
try:
    _jaxlib = importlib.metadata.version("jaxlib")
except importlib.metadata.PackageNotFoundError:
    _jaxlib = None
if _jaxlib == "0.10.2" and _YNN_OFF not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _YNN_OFF).strip()

# Headless rendering (mjx_fable.render): MuJoCo picks its GL backend from MUJOCO_GL when it is first
# imported. On Linux without a display the default (GLFW) cannot open a context, EGL can (Mesa on a
# CPU machine, the NVIDIA driver on a GPU one), so it is the default there when libEGL exists; a value
# already set wins. Without libEGL nothing is set, and only rendering fails (with a message).
if (sys.platform.startswith("linux") and "MUJOCO_GL" not in os.environ
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))):
    import ctypes.util

    if ctypes.util.find_library("EGL"):
        os.environ["MUJOCO_GL"] = "egl"

# A MUJOCO_GL that MuJoCo does not accept makes `import mujoco` itself raise, which would stop every
# command with a traceback. It is recorded here and MuJoCo imported without GL ("disable"), so that only
# rendering fails, with a line naming the variable (mjx_fable.render.check_gl); the variable is then put
# back as it was, for subprocesses. Linux's values (mujoco/rendering/classic/gl_context.py), lower-cased.
_GL_OK = ("", "glfw", "egl", "osmesa", "glx", "enable", "enabled", "on", "true", "1",
          "disable", "disabled", "off", "false", "0")
_gl = os.environ.get("MUJOCO_GL")
INVALID_MUJOCO_GL = _gl if (sys.platform.startswith("linux") and _gl is not None
                            and _gl.lower().strip() not in _GL_OK) else None


# MuJoCo and JAX take seconds to import; the command line answers --help and argument errors without
# them (mjx_fable.cli imports the rest only for the command that runs). So MuJoCo is not imported here:
# a finder on sys.meta_path wraps its first import, wherever it happens, in the two guards above and
# below, (1) MUJOCO_GL set to "disable" while `mujoco` itself loads when its value is one MuJoCo refuses,
# (2) stdout silenced while `mujoco.mjx` loads (it prints "Failed to import warp" when its optional Warp
# backend is absent; the JAX backend used here does not need it). Both then behave as if imported here.
class _MujocoImportGuard(importlib.abc.MetaPathFinder):
    """Finds `mujoco` and `mujoco.mjx` as the path finder does, and loads them under the guards above."""

    GUARDED = ("mujoco", "mujoco.mjx")

    def find_spec(self, fullname, path, target=None):
        if fullname not in self.GUARDED:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _GuardedLoader(spec.loader, fullname)
        return spec


class _GuardedLoader(importlib.abc.Loader):
    def __init__(self, loader, name: str):
        self._loader, self._name = loader, name

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        if self._name == "mujoco.mjx":
            with contextlib.redirect_stdout(io.StringIO()):
                self._loader.exec_module(module)
            return
        if INVALID_MUJOCO_GL is not None:
            os.environ["MUJOCO_GL"] = "disable"
        try:
            self._loader.exec_module(module)
        finally:
            if INVALID_MUJOCO_GL is not None:
                os.environ["MUJOCO_GL"] = INVALID_MUJOCO_GL


if "mujoco" not in sys.modules:
    sys.meta_path.insert(0, _MujocoImportGuard())

__version__ = "0.1.0"
