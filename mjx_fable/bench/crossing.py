"""`mjx-fable bench --part crossing`: what one control step's call out of XLA costs beyond the physics on
the native backend (robot.backend=native, mjx_fable/physics/native.py).

For each batch size B (individuals, each on the V variants of the config: V = 1, the nominal robot, by
default), in one process, per control step (every column over the same `steps` control steps of
`substeps` physics steps, the same native model and thread count):

* **rollout, ffi** (a) and **rollout, callback** (a'): the whole PID rollout on the native backend
  (`throughput.prepare_rollout`, rollout.controller=pid): CPG + encoder noise + PID + metrics in XLA and
  one call per control step to the physics, by the XLA FFI handler (native_ffi; measured where it
  builds) and by `jax.pure_callback` into `native.Stepper.step_words`.
* **physics** (b): the callback's own threaded stepping, `mujoco.rollout.Rollout.rollout` on the
  Stepper's per-robot models (`Stepper.model_for`), as many MjData as the Stepper uses and `substeps`
  per call, called from Python on preallocated float64 buffers, no JAX: MuJoCo's share. It replays the
  rollout's own torques, damping and friction (`replay`, from a traced run of the same evaluation), so
  it steps the same states: `replays_rollout` checks it ends in the rollout's last qpos, bit for bit.
* **host**: `native.Stepper.step_words`, the callback's host function, called the same way on the
  rollout's words: (b) plus the host's Python (the copies and casts into MuJoCo's float64 buffers, the
  model list, the blow-up checks, the result's packing).
* **controller**: the same rollout program with an engine that does no physics and no call out (the
  state passes through unchanged): the JAX controller's compute and XLA's loop.
* **empty callback** (c): a jitted `lax.scan` of `steps` vmapped `jax.pure_callback`s with the rollout's
  operand and result (uint32 (B, words in) -> (B, words out), `vmap_method="broadcast_all"`) whose host
  function does nothing (returns a preallocated buffer): the callback's mechanics alone.

crossing = rollout - physics - controller, per way of crossing: what a step pays to reach the physics
(JAX's packing and the call; for the callback also the host's Python); crossing_share = crossing /
rollout. The handler steps MuJoCo itself (the same mj_step calls as mujoco.rollout, in C++), so its
crossing also holds any difference between its loop and (b)'s. The columns are timed round-robin (one
call of each per round, `repeats` rounds, after a warm-up call of each), so a shared machine's load
falls on all of them alike; each is the median over the rounds, in microseconds per control step of the
whole batch (the samples are in the JSON).
"""

import dataclasses
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from mjx_fable import files, physics, robot
from mjx_fable import rollout as rollout_lib
from mjx_fable.bench import common, throughput
from mjx_fable.errors import ConfigError
from mjx_fable.physics import native, native_ffi

COLUMNS = ("rollout_ffi", "rollout_callback", "physics", "host", "controller", "empty_callback")
CROSSINGS = ("ffi", "callback")  # the ways to the physics: native_ffi's handler, jax.pure_callback


@dataclasses.dataclass(frozen=True, eq=False)
class StillEngine:
    """The native engine's state and name with no physics: `step` hands the state back unchanged. The
    rollout around it costs what its controller costs."""

    inner: native.Engine
    name: str = native.NAME

    def initial_state(self, dtype) -> native.NativeState:
        return self.inner.initial_state(dtype)

    def step(self, state, torque, damping, friction, model=None):
        return state


def _in_axes(s: common.Setup):
    """The in_axes tree of the problem's model batched over its variants (robot.batch_model)."""
    return robot.batch_model(physics.put_model(s.m), s.problem.spec.index, s.problem.variants)[1]


def with_engine(s: common.Setup, engine) -> common.Setup:
    """`s` with its native engine swapped for `engine` (same spec, model and variants)."""
    p = s.problem
    spec = dataclasses.replace(p.spec, engines={native.NAME: engine})
    return dataclasses.replace(s, problem=p._replace(spec=spec, evaluate=rollout_lib.make_evaluate(spec, _in_axes(s))))


def crossing_setups(s: common.Setup) -> dict[str, common.Setup]:
    """{"ffi": s through the FFI handler (where it builds), "callback": s through pure_callback, "still":
    s with no physics}."""
    st = s.problem.spec.engine.stepper
    out = {}
    for name in CROSSINGS:
        if name == "ffi" and native_ffi.library() is None:
            continue
        own = native.Stepper(s.m, st.index, st.substeps, st.threads, ffi=name == "ffi")
        out[name] = with_engine(s, native.Engine(own))
    out["still"] = with_engine(s, StillEngine(s.problem.spec.engine))
    return out


@dataclasses.dataclass
class Runner:
    """One column, ready to time: `run()` does `steps` control steps of the batch and blocks until done."""

    run: Callable[[], object]
    info: dict  # what the JSON records besides the timings (compile seconds, sizes, ...)
    close: Callable[[], None] = lambda: None


class Replay(NamedTuple):
    """What the rollout of B individuals (`throughput.prepare_rollout`) handed the physics at each control
    step, as the engine receives it (the rollout's dtype), and the states it got back."""

    torque: np.ndarray  # (steps, B, nu) N m, held over the substeps
    damping: np.ndarray  # (B,) N m s / rad
    friction: np.ndarray  # (steps, B), floored
    qpos: np.ndarray  # (B, nq) after the last step


def replay(s: common.Setup, batch: int, seed: int) -> Replay:
    """The rollout's own torques, damping and friction, from a traced run of the same evaluation of
    `batch` individuals on the V variants (one record per control step), robot p * V + v in the batch.
    Exact for robot.actuator=direct (the command is what the engine steps; run_crossing checks it)."""
    p = s.problem
    spec = dataclasses.replace(p.spec, cfg=dataclasses.replace(p.spec.cfg, trace_every=1))
    args = throughput.rollout_args(s, batch, seed)
    _, trace = jax.block_until_ready(rollout_lib.make_evaluate(spec, _in_axes(s))(*args))

    def per_step(a):  # (P, V, steps, ...) -> (steps, P * V, ...)
        a = np.asarray(a)
        return np.moveaxis(a.reshape((-1,) + a.shape[2:]), 0, 1)

    damping = np.tile(np.asarray(p.variants.hip_damping), batch)
    return Replay(torque=per_step(trace.torque), damping=damping, friction=per_step(trace.friction),
                  qpos=per_step(trace.qpos)[-1])


def rollout_runner(s: common.Setup, batch: int, seed: int) -> Runner:
    """A rollout column (a, a', controller: `crossing_setups`): the jitted evaluation of B individuals."""
    compiled, args, t_lower, t_compile = throughput.prepare_rollout(s, batch, seed)
    metrics, _ = jax.block_until_ready(compiled(*args))
    info = {"trace_lower_s": t_lower, "compile_s": t_compile,
            "invalid": int(np.sum(np.asarray(metrics.invalid))),
            "mean_distance_m": float(np.mean(np.asarray(metrics.distance)))}
    return Runner(lambda: jax.block_until_ready(compiled(*args)), info)


def physics_runner(stepper: native.Stepper, rep: Replay) -> Runner:
    """(b): `mujoco.rollout` on the Stepper's models with the rollout's torques, `substeps` per call, from
    numpy. `replays_rollout`: it ends in the rollout's own state (qpos in the rollout's dtype, bit for
    bit)."""
    steps, batch, nu = rep.torque.shape
    models = [[stepper.model_for(dv, fv) for dv, fv in zip(rep.damping.tolist(), f.tolist())] for f in rep.friction]
    n = max(1, min(stepper.threads, batch))  # as native.Stepper._ensure_pool
    datas = [mujoco.MjData(stepper.m) for _ in range(n)]
    pool = mj_rollout.Rollout(nthread=n if n > 1 else 0)
    u = [np.ascontiguousarray(np.broadcast_to(c[:, None, :], (batch, stepper.substeps, nu)), np.float64) for c in rep.torque]
    state = np.empty((batch, stepper.substeps, stepper.nstate))
    x0 = np.tile(stepper.x0, (batch, 1))

    def run():
        x = x0.copy()
        for mk, uk in zip(models, u):
            pool.rollout(mk, datas, x, uk, nstep=stepper.substeps, state=state, skip_checks=True)
            x[:] = state[:, -1]
        return x

    qpos = run()[:, 1:1 + stepper.m.nq].astype(rep.qpos.dtype)
    return Runner(run, {"threads": n, "replays_rollout": qpos.tobytes() == rep.qpos.tobytes()}, pool.close)


def host_runner(stepper: native.Stepper, rep: Replay) -> Runner:
    """`native.Stepper.step_words` per control step with the rollout's inputs, from numpy. Each step's
    words (state bits, torque, damping and friction in the rollout's dtype) are built beforehand; only
    the state bits are copied in per step (what JAX's packing does in the rollout)."""
    steps, batch, nu = rep.torque.shape
    dtype = rep.torque.dtype
    n_bits = 2 * stepper.nstate
    bits0 = np.tile(stepper.x0.view(np.uint32), (batch, 1))
    words = [np.concatenate([bits0, np.concatenate([c, rep.damping[:, None].astype(dtype), f[:, None]], axis=1)
                             .astype(dtype).view(np.uint32)], axis=1) for c, f in zip(rep.torque, rep.friction)]

    def run():
        out = bits0
        for w in words:
            w[:, :n_bits] = out[:, :n_bits]
            out = stepper.step_words(w, nu, dtype)
        return out[:, n_bits:].view(dtype)[:, :stepper.m.nq]

    return Runner(run, {"threads": stepper.threads, "replays_rollout": run().tobytes() == rep.qpos.tobytes()})


def empty_callback_runner(s: common.Setup, batch: int) -> Runner:
    """(c): `steps` vmapped callbacks of the rollout's words in one jitted scan, doing nothing."""
    spec = s.problem.spec
    width = np.dtype(spec.data0.qpos.dtype).itemsize // 4
    st = spec.engine.stepper
    n_bits = 2 * st.nstate
    n_in = n_bits + (st.m.nu + 2) * width  # state bits, torque, damping and friction (native.step)
    n_out = n_bits + (st.m.nq + st.m.nv) * width  # state bits, qpos and qvel
    out_shape = jax.ShapeDtypeStruct((n_out,), jnp.uint32)
    buffer = np.zeros((batch, n_out), np.uint32)

    def host(words):
        return buffer

    def one(words):
        def step(w, _):
            out = jax.pure_callback(host, out_shape, w, vmap_method="broadcast_all")
            return jnp.concatenate([out[:n_bits], w[n_bits:]]), None

        return jax.lax.scan(step, words, None, length=s.steps)[0]

    words = jnp.zeros((batch, n_in), jnp.uint32)
    compiled, t_lower, t_compile = common.compile_timed(jax.jit(jax.vmap(one)), words)
    jax.block_until_ready(compiled(words))
    return Runner(lambda: jax.block_until_ready(compiled(words)),
                  {"trace_lower_s": t_lower, "compile_s": t_compile, "words_in": n_in, "words_out": n_out})


def derived(r: dict) -> dict:
    """Per way of crossing: crossing = rollout - physics - controller (us per control step) and its share
    of the rollout; and the host function's Python (host - physics)."""
    us = {k: r[k]["us_per_control_step"] for k in COLUMNS if "us_per_control_step" in r.get(k, {})}
    out = {}
    for way in CROSSINGS:
        if {f"rollout_{way}", "physics", "controller"} <= us.keys():
            out[f"crossing_{way}_us"] = us[f"rollout_{way}"] - us["physics"] - us["controller"]
            out[f"crossing_{way}_share"] = out[f"crossing_{way}_us"] / us[f"rollout_{way}"]
    if {"host", "physics"} <= us.keys():
        out["host_python_us"] = us["host"] - us["physics"]
    return out


def run_crossing(out: Path, steps: int, batches: list[int], repeats: int, overrides: list[str], seed: int,
                 console) -> dict:
    """The table of the module docstring, per batch; the JSON is rewritten after every batch's warm-up
    and after its timings."""
    # The physics columns replay the command held over the substeps: the direct actuator (the crossing is
    # what is measured; the actuator's sum of jobs is a few multiply-adds in the controller's program).
    overrides = ["robot.backend=native", "rollout.controller=pid", "robot.actuator=direct", *overrides]
    s = common.make_setup(steps, overrides)
    if s.cfg.robot.actuator != "direct":
        raise ConfigError(f"--part crossing: needs robot.actuator=direct, got {s.cfg.robot.actuator!r}")
    setups = crossing_setups(s)
    stepper = s.problem.spec.engine.stepper
    rc = s.cfg.robot
    doc = {"schema": common.SCHEMA, "part": "crossing", "meta": common.metadata(stepper.threads),
           "config": {"steps": steps, "batches": batches, "repeats": repeats, "overrides": overrides,
                      "substeps": rc.substeps, "timestep": rc.timestep, "control_period": rc.control_period,
                      "native_threads": stepper.threads, "controller": s.cfg.rollout.controller,
                      "crossings": [w for w in CROSSINGS if w in setups], "ffi_unavailable": native_ffi.reason(),
                      "columns": list(COLUMNS)},
           "results": []}
    for batch in batches:
        r = {"batch": batch}
        doc["results"].append(r)
        t0 = time.perf_counter()
        own = native.Stepper(s.m, stepper.index, stepper.substeps, stepper.threads, ffi=False)
        runners = {f"rollout_{w}": rollout_runner(setups[w], batch, seed) for w in CROSSINGS if w in setups}
        rep = replay(s, batch, seed)
        runners.update(physics=physics_runner(own, rep), host=host_runner(own, rep),
                       controller=rollout_runner(setups["still"], batch, seed),
                       empty_callback=empty_callback_runner(s, batch))
        try:
            for name, runner in runners.items():
                t1 = time.perf_counter()
                runner.run()  # warm-up
                r[name] = {**runner.info, "first_call_s": time.perf_counter() - t1, "wall_samples_s": []}
            files.write_json(out, doc)
            for _ in range(repeats):
                for name, runner in runners.items():
                    t1 = time.perf_counter()
                    runner.run()
                    r[name]["wall_samples_s"].append(time.perf_counter() - t1)
        finally:
            for runner in runners.values():
                runner.close()
            own.close()
        for name in runners:
            wall = common.median(r[name]["wall_samples_s"])
            r[name].update(wall_s=wall, us_per_control_step=1e6 * wall / steps)
        r.update(derived(r))
        files.write_json(out, doc)
        console.print(f"  B={batch:<5d} " + ", ".join(f"{k} {r[k]['us_per_control_step']:.1f}" for k in runners)
                      + " us per control step; " + ", ".join(
                          f"crossing {w} {r[f'crossing_{w}_us']:.1f} us ({100 * r[f'crossing_{w}_share']:.0f} %)"
                          for w in CROSSINGS if f"crossing_{w}_us" in r)
                      + f"  ({time.perf_counter() - t0:.1f} s)")
    return doc


def crossing_markdown(doc: dict) -> str:
    c = doc["config"]
    lines = [f"{c['steps']} control steps x {c['substeps']} substeps, {c['controller']} controller, native "
             f"{c['native_threads']} threads; microseconds per control step of the whole batch (median of "
             f"{c['repeats']} round-robin rounds)."
             + ("" if "ffi" in c.get("crossings", ()) else f" No FFI handler: {c.get('ffi_unavailable', '?')}."), "",
             "| B | rollout, ffi (a) | rollout, callback (a') | physics (b) | host | controller | empty callback (c) "
             "| crossing, ffi = a - b - controller | crossing, callback = a' - b - controller |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["results"]:
        cells = [str(r["batch"])] + [common.fmt(r.get(k, {}).get("us_per_control_step"), ".1f") for k in COLUMNS]
        for w in CROSSINGS:
            us, share = r.get(f"crossing_{w}_us"), r.get(f"crossing_{w}_share")
            cells.append("-" if us is None else f"{us:.1f} ({100 * share:.0f} %)")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
