"""Native MuJoCo physics behind the same rollout: `robot.backend: native`.

The controller (CPG, encoder noise, PID, cerebellum, metrics, traces) stays the JAX code of
mjx_fable.rollout, inside the same jitted `lax.scan`. Only the physics substeps of a control step go to
native MuJoCo (C, float64): one call out of XLA per control step hands the whole batch's torques to
MuJoCo, which steps every robot `substeps` times on a thread pool and returns the new states. With
`vmap_method="broadcast_all"` the call sees the batch as leading axes, so a vmapped generation costs one
call per control step, not one per robot. The call is an XLA FFI handler (native_ffi.cc, built on first
use) where it builds and the program runs on the CPU, else a `jax.pure_callback` into `Stepper.step_words`
(mujoco.rollout.Rollout); the two give the same bits (tests/physics/test_native.py). The handler spares
the callback's cost, about 100 us a control step on a 2-core VM (BENCHMARKS.md, "The native crossing").

The state that crosses the callback is MuJoCo's float64 full-physics state (time, qpos, qvel, act, ...),
carried in the scan as its raw bits (`uint32`, two per double): the JAX program may run in float32, but
the physics state is never rounded. The controller reads qpos and qvel as the rollout's dtype.

What stays the same as under MJX: per-robot hip damping and ground friction (floored at
robot.MIN_FRICTION, as written into MJX) are written into the native model of each rollout (one model
per distinct (damping, friction) pair, cached); friction schedules switch at the same control step. What
differs: the physics itself (float64 C MuJoCo instead of MJX's solver in float32, docs/physics.md), and
the solver is warm-started from zero at every control step (mujoco.rollout resets the warm start per
call; measured effect on a 0.8 s open-loop run: 6e-7 rad). A rollout's result does not depend on the
batch it sits in, the thread count or the order (each rollout is stepped alone on one thread).

A blow-up: native MuJoCo resets an unstable simulation to the model's qpos0 (a warning, no NaN), skips
a NaN damping and zeroes a non-finite control. mujoco.rollout stops a rollout at the first instability
warning and repeats its last state, so the state's clock falls behind: the callback checks the clock and
its inputs, and gives such rollouts a NaN state, so the rollout's `invalid` flag fires as under MJX.
"""


import copy
import dataclasses
import os
import threading
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from mjx_fable.errors import ConfigError
from mjx_fable.physics import native_ffi

NAME = "native"
STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
MAX_CACHED_MODELS = 4096  # distinct (damping, friction) models kept; the cache is cleared beyond it


class NativeState(NamedTuple):
    """The scan carry's physics state under `robot.backend: native`."""

    bits: jax.Array  # (2 * nstate,) uint32: MuJoCo's float64 full-physics state, bit for bit
    qpos: jax.Array  # (nq,) the rollout's dtype
    qvel: jax.Array  # (nv,)


THREADS_ENV = "MJX_FABLE_NATIVE_THREADS"


def env_int(name: str, low: int) -> int | None:
    """The integer environment variable `name` (None when unset or empty); ConfigError naming it when it is
    not an integer >= `low`."""
    env = os.environ.get(name, "").strip()
    if not env:
        return None
    try:
        value = int(env)
    except ValueError:
        raise ConfigError(f"{name}: expected an integer >= {low}, got {env!r}") from None
    if value < low:
        raise ConfigError(f"{name}: expected an integer >= {low}, got {value}")
    return value


def default_threads() -> int:
    """Threads of the native pool: `MJX_FABLE_NATIVE_THREADS`, else every core this process may use."""
    env = env_int(THREADS_ENV, 1)
    if env is not None:
        return env
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Stepper:
    """Steps a batch of native robots `substeps` physics steps; the host side of the callback, and the
    key of the FFI handler's copy of it (`ffi_key`, None without the handler).

    Holds the compiled MjModel, per-(damping, friction) model copies, one MjData per thread and the
    thread pool. `index` names where a robot's damping and friction go: its `hip_dof` (dof addresses)
    and `friction_geoms` (geom ids), e.g. a `robot.RobotIndex`. Hashed by identity (it is static in the
    rollout spec); a lock makes concurrent callbacks from two running programs safe (the handler has
    its own). The handler copies `m` here: change a model before a Stepper is built on it, not after.
    """

    def __init__(self, m: mujoco.MjModel, index, substeps: int, threads: int | None = None,
                 ffi: bool | None = None):
        self.m = m
        self.index = index
        self.substeps = int(substeps)
        self.threads = default_threads() if threads is None else max(1, int(threads))
        # The FFI handler's stepper of the same model (native_ffi), None to cross by pure_callback:
        # ffi=None takes the handler where it builds, True insists on it, False declines it.
        self.ffi_key = None
        if ffi is None or ffi:
            self.ffi_key = native_ffi.open_stepper(m, index.hip_dof, index.friction_geoms, self.substeps,
                                                   self.threads)
            if ffi and self.ffi_key is None:
                raise RuntimeError(f"native FFI handler unavailable: {native_ffi.reason()}")
        self.nstate = mujoco.mj_stateSize(m, STATE_SPEC)
        self._models: dict[tuple[float, float], mujoco.MjModel] = {}
        self._pool = None
        self._datas: list[mujoco.MjData] = []
        self._lock = threading.Lock()
        self._last = None  # (damping and friction bytes, models) of the last call
        self._bufs = None  # step_words' float64 buffers of the last batch size
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, 0)
        mujoco.mj_forward(m, d)
        self.x0 = np.empty(self.nstate)
        mujoco.mj_getState(m, d, self.x0, STATE_SPEC)

    def _ensure_pool(self, batch: int):
        n = max(1, min(self.threads, batch))
        if self._pool is None or len(self._datas) < n:
            if self._pool is not None:
                self._pool.close()
            self._pool = mj_rollout.Rollout(nthread=n if n > 1 else 0)
            self._datas = [mujoco.MjData(self.m) for _ in range(n)]

    def model_for(self, damping: float, friction: float) -> mujoco.MjModel:
        """The native model with this hip damping and ground friction (cached per pair)."""
        key = (float(damping), float(friction))
        m = self._models.get(key)
        if m is None:
            if len(self._models) >= MAX_CACHED_MODELS:
                self._models.clear()
            m = _copy_model(self.m)
            m.dof_damping[self.index.hip_dof] = key[0]
            m.geom_friction[self.index.friction_geoms, 0] = key[1]
            self._models[key] = m
        return m

    def _models_for(self, damp_mu: np.ndarray) -> list[mujoco.MjModel]:
        """One model per robot from damp_mu (b, 2): damping and friction; the list of the last call is
        reused while they stay the same (every control step of a rollout between friction changes),
        sparing a per-robot lookup."""
        key = damp_mu.tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        models = [self.model_for(dv, fv) for dv, fv in damp_mu.tolist()]
        self._last = (key, models)
        return models

    def step(self, bits: np.ndarray, ctrl: np.ndarray, damping: np.ndarray, friction: np.ndarray):
        """bits (..., 2 nstate) uint32, ctrl (..., nu) held over the substeps or (..., substeps * nu) one
        per substep, damping (...), friction (...) -> (bits, qpos, qvel), qpos and qvel float64.

        The numpy face of `step_words`, for tests and tools: packs the inputs as float64 words."""
        bits = np.asarray(bits, np.uint32)
        batch_shape = bits.shape[:-1]
        b = int(np.prod(batch_shape, dtype=np.int64))
        ctrl = np.asarray(ctrl, np.float64).reshape(b, -1)
        nums = np.concatenate([ctrl, np.asarray(damping, np.float64).reshape(b, 1),
                               np.asarray(friction, np.float64).reshape(b, 1)], axis=1)
        words = np.concatenate([bits.reshape(b, -1), nums.view(np.uint32)], axis=1)
        out = self.step_words(words, ctrl.shape[1], np.float64)
        n_bits = 2 * self.nstate
        qv = out[:, n_bits:].view(np.float64)
        m = self.m
        return (out[:, :n_bits].reshape(batch_shape + (n_bits,)), qv[:, :m.nq].reshape(batch_shape + (m.nq,)),
                qv[:, m.nq:].reshape(batch_shape + (m.nv,)))

    def step_words(self, words: np.ndarray, n_u: int, dtype) -> np.ndarray:
        """One control step of a batch, one uint32 buffer each way (the host side of `step`'s callback).

        words (b, 2 nstate + (n_u + 2) w) uint32: each robot's float64 full-physics state bits, then its
        torque (n_u = nu held, or substeps * nu one row per substep), hip damping and ground friction as
        the words of `dtype` (w = itemsize / 4) -> (b, 2 nstate + (nq + nv) w) uint32: the new state's bits,
        then its qpos and qvel as `dtype`. Copies per call: the states and torques into the pool's
        float64 buffers (the casts included), the last substep's state and its qpos, qvel into the result.
        """
        m = self.m
        b = words.shape[0]
        n_bits = 2 * self.nstate
        nu = m.nu
        nums = words[:, n_bits:].view(dtype)  # (b, n_u + 2): torque, damping, friction
        with self._lock:
            x, u, state = self._buffers(b)
            x.view(np.uint32)[:] = words[:, :n_bits]
            u[:] = nums[:, :n_u].reshape(b, -1, nu)  # (b, 1 or substeps, nu) -> float64, held rows broadcast
            self._ensure_pool(b)
            models = self._models_for(nums[:, n_u:])
            self._pool.rollout(models, self._datas, x, u, nstep=self.substeps, state=state, skip_checks=True)
            new = state[:, -1]  # (b, nstate), a view into the buffer: rewritten by the next call only
            # mujoco.rollout stops a rollout at MuJoCo's first instability warning (after which MuJoCo
            # resets it) and repeats its last state to the end of the call, so its clock falls behind.
            dt = m.opt.timestep
            reset = np.abs(new[:, 0] - (x[:, 0] + self.substeps * dt)) > 0.5 * dt
            # What MJX would turn into NaN, native MuJoCo hides: it skips a NaN damping, zeroes a bad
            # control (the first substep's is checked) and resets an unstable robot to qpos0. Such rollouts
            # get NaN positions (the rollout's `invalid`), and a NaN state, so they stay invalid.
            finite = np.isfinite(nums)
            bad = reset | ~(finite[:, :nu].all(axis=1) & finite[:, n_u:].all(axis=1) & np.isfinite(x).all(axis=1))
            if bad.any():
                new[bad] = np.nan
            out = np.empty((b, n_bits + (m.nq + m.nv) * (np.dtype(dtype).itemsize // 4)), np.uint32)
            out[:, :n_bits] = new.view(np.uint32)
            out[:, n_bits:].view(dtype)[:] = new[:, 1:1 + m.nq + m.nv]  # time first, then qpos, qvel
        return out

    def _buffers(self, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The float64 buffers of a call of b robots: initial states (b, nstate), controls (b, substeps,
        nu), states (b, substeps, nstate); kept for the last batch size (used under the lock)."""
        if self._bufs is None or self._bufs[0].shape[0] != b:
            self._bufs = (np.empty((b, self.nstate)), np.empty((b, self.substeps, self.m.nu)),
                          np.empty((b, self.substeps, self.nstate)))
        return self._bufs

    def close(self):
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass


def _copy_model(m: mujoco.MjModel) -> mujoco.MjModel:
    return copy.copy(m)  # MjModel's copy is a full mj_copyModel


def _qpos_qvel(m: mujoco.MjModel, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """qpos and qvel (views) of full-physics states x (..., nstate): time comes first, then qpos, qvel."""
    return x[..., 1:1 + m.nq], x[..., 1 + m.nq:1 + m.nq + m.nv]


def initial_state(stepper: Stepper, dtype) -> NativeState:
    """The standing keyframe as the scan's first physics state."""
    qpos, qvel = _qpos_qvel(stepper.m, stepper.x0)
    return NativeState(bits=jnp.asarray(stepper.x0.view(np.uint32)), qpos=jnp.asarray(qpos, dtype),
                       qvel=jnp.asarray(qvel, dtype))


def step(stepper: Stepper, state: NativeState, torque: jax.Array, damping: jax.Array, friction: jax.Array) -> NativeState:
    """`substeps` native physics steps with `torque` (nu,) held, or `torque` (substeps, nu) one row per
    substep (pure from JAX's side; one FFI call or callback per batch).

    Everything crosses as one `uint32` array each way (state bits, then the torque, damping and
    friction, or qpos and qvel, as the raw bits of the rollout's dtype): JAX converts every callback
    argument separately (most of a small batch's callback cost, measured), and it would canonicalise a
    float64 result to float32 on the thread that runs the callback, where a caller's jax.enable_x64
    context does not reach.
    """
    dtype = state.qpos.dtype
    width = np.dtype(dtype).itemsize // 4  # uint32 words per number
    m = stepper.m
    n_bits = state.bits.shape[-1]
    torque = torque.reshape(-1)
    packed = jnp.concatenate([state.bits, _to_words(torque.astype(dtype)),
                              _to_words(jnp.stack([damping, friction]).astype(dtype))])
    out_shape = jax.ShapeDtypeStruct((n_bits + (m.nq + m.nv) * width,), jnp.uint32)
    n_u = torque.shape[-1]

    def host(words):
        words = np.asarray(words)
        batch = words.shape[:-1]
        return stepper.step_words(words.reshape(-1, words.shape[-1]), n_u, dtype).reshape(batch + (-1,))

    def callback(words):
        return jax.pure_callback(host, out_shape, words, vmap_method="broadcast_all")

    if stepper.ffi_key is None:
        out = callback(packed)
    else:  # the handler where the program runs on the CPU (it is registered there), else the callback
        out = jax.lax.platform_dependent(packed, default=callback, cpu=lambda words: native_ffi.step_call(
            stepper.ffi_key, words, n_u, width, out_shape.shape[0]))
    nums = _from_words(out[n_bits:], dtype)
    return NativeState(out[:n_bits], nums[:m.nq], nums[m.nq:])


@dataclasses.dataclass(frozen=True, eq=False)
class Engine:
    """The native engine of the physics interface (mjx_fable.physics): `initial_state` and `step` above,
    bound to one `Stepper`. The model handed to `step` is not read: damping and friction pick the native
    model copy per robot."""

    stepper: Stepper
    name: str = NAME

    def initial_state(self, dtype) -> NativeState:
        return initial_state(self.stepper, dtype)

    def step(self, state: NativeState, torque: jax.Array, damping: jax.Array, friction: jax.Array,
             model=None) -> NativeState:
        return step(self.stepper, state, torque, damping, friction)


def build(m: mujoco.MjModel, index, substeps: int, data0=None) -> Engine:
    """The native engine of model `m` (registry signature, mjx_fable.physics.ENGINES; `data0` unused)."""
    return Engine(Stepper(m, index, substeps))


def _to_words(x: jax.Array) -> jax.Array:
    """(n,) float32 or float64 -> (n * width,) uint32, the same bytes."""
    return jax.lax.bitcast_convert_type(x, jnp.uint32).reshape(-1)


def _from_words(w: jax.Array, dtype) -> jax.Array:
    """The inverse of `_to_words`."""
    width = np.dtype(dtype).itemsize // 4
    return jax.lax.bitcast_convert_type(w.reshape(-1, width) if width > 1 else w, dtype)
