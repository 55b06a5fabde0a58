"""Physics: the engines that step the robot, the rule that picks one, and where its program runs.

Two engines, one module each: `mjx` (MuJoCo's JAX port, on the JAX device: a GPU pays at large
batches) and `native` (C MuJoCo on the host's cores, through one callback per control step). The config
names one in `robot.backend` (`BACKENDS`: "auto" or an engine).

**The interface.** An engine is a small immutable object; the rollout (mjx_fable.rollout) reaches the
physics only through it, and never learns which one runs:

    state = engine.initial_state(dtype)                          # the standing keyframe
    state = engine.step(state, torque, damping, friction, model)  # one control step

`state` has `qpos` and `qvel` (the rollout's dtype) and is the scan carry's physics part. `torque` is
(nu,) N m held over the control step's substeps, or (substeps, nu) one row per substep (robot.actuator);
`damping` (N m s/rad, the hips') and `friction` (the ground's, floored) are this rollout's, and `model`
is its `mjx.Model`, which already carries both: each engine reads what it needs. A new engine (MJX-Warp,
say) is one module with an `Engine` and a `build(m, index, substeps, data0)`, and one entry in
`ENGINES`.

**The auto rule.** Inside a program already built, `resolve` turns "auto" into native on a CPU and MJX on
an accelerator. A command chooses per call, before it builds its program, with `choose`: native on a
CPU machine; MJX when the batch is sharded over devices; on an accelerator machine native up to
`native_max_batch()` rollouts (run on the host) and MJX above. The chosen name is returned to the
caller, which records it (reproduce's stages.json).

**Placement.** `on_host` says whether a program with a given engine runs on the host CPU device rather
than the default one (native physics on an accelerator machine, so that the controller and MuJoCo meet
without a device round trip per control step); `device` is the context to build and run it in, and
`to_device` moves arrays built before the choice.

Nothing here knows the Fable robot: the engines take a MuJoCo model and the indices its per-rollout
damping and friction go to.
"""

import contextlib
from typing import Any, Callable, NamedTuple, Protocol

import jax
import mujoco
from mujoco import mjx as mjx_lib

from mjx_fable.errors import ConfigError
from mjx_fable.physics import mjx, native


class Engine(Protocol):
    """What the rollout calls (see the module docstring)."""

    name: str

    def initial_state(self, dtype) -> Any: ...

    def step(self, state: Any, torque: jax.Array, damping: jax.Array, friction: jax.Array,
             model: mjx_lib.Model) -> Any: ...


class Kind(NamedTuple):
    """A registered engine: how to build one, and where it runs."""

    build: Callable[[mujoco.MjModel, Any, int, mjx_lib.Data], Engine]  # (model, index, substeps, data0)
    host: bool  # steps on the host's cores: its program runs on the host CPU device (`on_host`), and
    # jax.sharding cannot split it over devices


ENGINES = {
    mjx.NAME: Kind(build=mjx.build, host=False),
    native.NAME: Kind(build=native.build, host=True),
}
BACKENDS = ("auto", *ENGINES)


def candidates(backend: str) -> tuple[str, ...]:
    """The engines `backend` may resolve to: every one for "auto", else itself."""
    if backend == "auto":
        return tuple(ENGINES)
    if backend not in ENGINES:
        raise ValueError(f"robot.backend: must be one of {list(BACKENDS)}, got {backend!r}")
    return (backend,)


def build(backend: str, m: mujoco.MjModel, index, substeps: int, data0: mjx_lib.Data) -> dict[str, Engine]:
    """{name: engine} of model `m` for every engine `backend` may resolve to (`candidates`). `index` names
    where per-rollout damping and friction go (`hip_dof`, `friction_geoms`: a robot.RobotIndex); data0 is
    the initial `mjx.Data`."""
    return {name: ENGINES[name].build(m, index, substeps, data0) for name in candidates(backend)}


def check_shardable(backend: str, key: str) -> None:
    """ConfigError naming `key` (evolve.shard, study.shard) unless jax.sharding can split `backend`'s
    batch over the devices: "auto" (it resolves to MJX when sharded) or an engine that runs on them."""
    if backend != "auto" and ENGINES[backend].host:
        ok = " or ".join(name for name, kind in ENGINES.items() if not kind.host)
        raise ConfigError(f"{key}=true needs robot.backend {ok} or auto (the {backend} backend runs on "
                          "the host's cores, not on the sharded devices)")


def resolve(backend: str, batch: int = 1, sharded: bool = False) -> str:
    """The physics backend a jitted evaluation of `batch` rollouts traces with: `backend` itself unless it
    is "auto".

    auto: on a CPU, native MuJoCo (8-30x faster than MJX there at every batch, BENCHMARKS.md); on an
    accelerator, MJX (inside a program already placed on the accelerator the host is out of reach);
    sharded runs (evolve.shard / study.shard) always MJX, the backend jax.sharding splits. The commands
    choose per batch before they build a program, with `choose`.
    """
    if backend != "auto":
        return backend
    if sharded:
        return "mjx"
    return "native" if jax.default_backend() == "cpu" else "mjx"


# On an accelerator machine, auto runs a batch of at most this many rollouts per native thread on the
# host (the JAX controller on the host CPU device, the physics in native MuJoCo) and larger batches in
# MJX on the accelerator. `mjx-fable bench --part sweep` on an H200 machine (16 host threads, the
# paper's two-arm sweep): B = 20 native 3.3x faster than MJX; B = 200 native 12.1 s a generation
# against ~14 s for MJX from its measured latencies; B = 2000 native 104 s against ~21 s. The
# crossover lies near B = 250, so 16 per thread (BENCHMARKS.md, "Backends on a GPU machine").
# MJX_FABLE_NATIVE_MAX_BATCH overrides the product (rollouts per call).
NATIVE_BATCH_PER_THREAD = 16


MAX_BATCH_ENV = "MJX_FABLE_NATIVE_MAX_BATCH"


def native_max_batch() -> int:
    """The largest batch auto steps natively on an accelerator machine (see NATIVE_BATCH_PER_THREAD)."""
    env = native.env_int(MAX_BATCH_ENV, 0)
    return env if env is not None else NATIVE_BATCH_PER_THREAD * native.default_threads()


def check_environment() -> None:
    """ConfigError naming the variable when MJX_FABLE_NATIVE_THREADS or MJX_FABLE_NATIVE_MAX_BATCH is set but
    not a valid integer. Commands check them at their start: a machine whose physics would never read one
    (MAX_BATCH on a CPU machine) still tells the user it is wrong, not ignore it."""
    native.default_threads()
    native_max_batch()


def choose(backend: str, batch: int, sharded: bool = False) -> str:
    """The backend a command (an evolution, a chunk of a test) uses for `batch` rollouts, chosen before its
    program is built: `backend` unless "auto"; auto is native on a CPU machine, MJX when sharded, and on
    an accelerator machine native up to `native_max_batch()` rollouts (run on the host, `device`),
    MJX above."""
    if backend != "auto" or sharded or jax.default_backend() == "cpu":
        return resolve(backend, batch, sharded)
    return "native" if batch <= native_max_batch() else "mjx"


def on_host(backend: str) -> bool:
    """Whether a program with this physics backend runs on the host CPU device rather than the default
    one: native physics on an accelerator machine, so the controller and MuJoCo meet without a device
    round trip per control step."""
    return backend in ENGINES and ENGINES[backend].host and jax.default_backend() != "cpu"


def device(backend: str):
    """A context that makes JAX create arrays and run programs where `backend` should run: the host CPU
    device for `on_host` backends, else the default device (a no-op)."""
    return jax.default_device(jax.local_devices(backend="cpu")[0]) if on_host(backend) else contextlib.nullcontext()


def put_model(m: mujoco.MjModel):
    """mjx.put_model on this process's first device. MJX's own default is `jax.devices()[0]`, which in a run
    over several processes (mjx_fable.cluster) is process 0's device: another process's arrays would then
    live on a device it cannot address (its eager ops crashed, measured). One process: the same device."""
    return mjx_lib.put_model(m, device=jax.local_devices()[0])


def put_data(m: mujoco.MjModel, d: mujoco.MjData):
    """mjx.put_data on this process's first device (`put_model`)."""
    return mjx_lib.put_data(m, d, device=jax.local_devices()[0])


def to_device(backend: str, tree):
    """`tree` moved onto the device `device(backend)` runs on (unchanged where that is the default):
    arrays built before the choice (an mjx.Model put on the accelerator) follow the program."""
    return jax.device_put(tree, jax.local_devices(backend="cpu")[0]) if on_host(backend) else tree
