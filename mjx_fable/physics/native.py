"""Native MuJoCo physics behind the same rollout: `robot.backend: native`.

The controller (CPG, encoder noise, PID, cerebellum, metrics, traces) stays the JAX code of
mjx_fable.rollout, inside the same jitted `lax.scan`. Only the physics substeps of a control step go to
native MuJoCo (C, float64): one `jax.pure_callback` per control step hands the whole batch's torques to
`mujoco.rollout.Rollout`, which steps every robot `substeps` times on a thread pool and returns the new
states. With `vmap_method="broadcast_all"` the callback sees the batch as leading axes, so a vmapped
generation costs one callback per control step, not one per robot.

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

NAME = "native"
STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
MAX_CACHED_MODELS = 4096  # distinct (damping, friction) models kept; the cache is cleared beyond it


class NativeState(NamedTuple):
    """The scan carry's physics state under `robot.backend: native`."""

    bits: jax.Array  # (2 * nstate,) uint32: MuJoCo's float64 full-physics state, bit for bit
    qpos: jax.Array  # (nq,) the rollout's dtype
    qvel: jax.Array  # (nv,)


def default_threads() -> int:
    """Threads of the native pool: `MJX_FABLE_NATIVE_THREADS`, else every core this process may use."""
    env = os.environ.get("MJX_FABLE_NATIVE_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Stepper:
    """Steps a batch of native robots `substeps` physics steps; the host side of the callback.

    Holds the compiled MjModel, per-(damping, friction) model copies, one MjData per thread and the
    thread pool. `index` names where a robot's damping and friction go: its `hip_dof` (dof addresses)
    and `friction_geoms` (geom ids), e.g. a `robot.RobotIndex`. Hashed by identity (it is static in the rollout spec); a lock makes concurrent
    callbacks from two running programs safe.
    """

    def __init__(self, m: mujoco.MjModel, index, substeps: int, threads: int | None = None):
        self.m = m
        self.index = index
        self.substeps = int(substeps)
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self.nstate = mujoco.mj_stateSize(m, STATE_SPEC)
        self._models: dict[tuple[float, float], mujoco.MjModel] = {}
        self._pool = None
        self._datas: list[mujoco.MjData] = []
        self._lock = threading.Lock()
        self._last = None  # (damping and friction bytes, models) of the last call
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

    def _models_for(self, damp: np.ndarray, mu: np.ndarray) -> list[mujoco.MjModel]:
        """One model per robot; the list of the last call is reused while damping and friction stay the
        same (every control step of a rollout between friction changes), sparing a per-robot lookup."""
        key = (damp.tobytes(), mu.tobytes())
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        models = [self.model_for(dv, fv) for dv, fv in zip(damp.tolist(), mu.tolist())]
        self._last = (key, models)
        return models

    def step(self, bits: np.ndarray, ctrl: np.ndarray, damping: np.ndarray, friction: np.ndarray):
        """bits (..., 2 nstate) uint32, ctrl (..., nu) held over the substeps or (..., substeps * nu) one
        per substep, damping (...), friction (...) -> (bits, qpos, qvel)."""
        batch_shape = bits.shape[:-1]
        b = int(np.prod(batch_shape, dtype=np.int64))
        x = np.ascontiguousarray(bits, dtype=np.uint32).reshape(b, 2 * self.nstate).view(np.float64)
        nu = self.m.nu
        u = np.ascontiguousarray(ctrl, dtype=np.float64).reshape(b, -1, nu)  # (b, 1 or substeps, nu)
        u = np.broadcast_to(u, (b, self.substeps, nu))
        damp = np.asarray(damping, np.float64).reshape(b)
        mu = np.asarray(friction, np.float64).reshape(b)
        with self._lock:
            self._ensure_pool(b)
            models = self._models_for(damp, mu)
            state = np.empty((b, self.substeps, self.nstate))
            self._pool.rollout(models, self._datas, x, np.ascontiguousarray(u), nstep=self.substeps,
                               state=state, skip_checks=True)
        new = np.ascontiguousarray(state[:, -1])
        m = self.m
        # mujoco.rollout stops a rollout at MuJoCo's first instability warning (after which MuJoCo resets
        # it) and repeats its last state to the end of the call, so its clock falls behind.
        dt = m.opt.timestep
        reset = np.abs(new[:, 0] - (x[:, 0] + self.substeps * dt)) > 0.5 * dt
        # What MJX would turn into NaN, native MuJoCo hides: it skips a NaN damping, zeroes a bad control
        # and resets an unstable robot to qpos0. Such rollouts get NaN positions (the rollout's `invalid`),
        # and a NaN state, so they stay invalid.
        bad = reset | ~np.isfinite(damp) | ~np.isfinite(mu) | ~np.all(np.isfinite(u[:, 0]), axis=1) \
            | ~np.all(np.isfinite(x), axis=1)
        new[bad] = np.nan
        qpos, qvel = _qpos_qvel(m, new)  # views of the fresh `new`, which nothing writes to after this
        out_bits = new.view(np.uint32).reshape(batch_shape + (2 * self.nstate,))
        return out_bits, qpos.reshape(batch_shape + (m.nq,)), qvel.reshape(batch_shape + (m.nv,))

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
    substep (pure from JAX's side; one callback per batch).

    Everything crosses the callback as one `uint32` array each way (state bits, then the torque, damping
    and friction, or qpos and qvel, as the raw bits of the rollout's dtype): JAX converts every callback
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
        words = np.ascontiguousarray(words, np.uint32)
        batch = words.shape[:-1]
        flat = words.reshape(-1, words.shape[-1])
        nums = np.ascontiguousarray(flat[:, n_bits:]).view(dtype)
        bits, q, v = stepper.step(flat[:, :n_bits], nums[:, :n_u], nums[:, n_u], nums[:, n_u + 1])
        back = np.concatenate([q, v], axis=1).astype(dtype).view(np.uint32)
        return np.concatenate([bits, back], axis=1).reshape(batch + (-1,))

    out = jax.pure_callback(host, out_shape, packed, vmap_method="broadcast_all")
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
