"""Many processes, one run: the simulating commands over jax.distributed (issue 28).

A run over N processes (one per host, or per GPU, or two on a 2-core CPU) is N copies of the same
command, started by the cluster's launcher (SLURM's srun, mpirun, Kubernetes) or by hand, that meet
at a coordinator (process 0's HOST:PORT) through `jax.distributed.initialize`. Every process builds the
same problem and the same strategy state; each generation, each process evaluates its own contiguous
part of the generation's rollouts (runs x individuals x variants, flattened), the parts are gathered
(`process_allgather`, gloo on a CPU), and every process tells its strategy the whole generation, so the
states stay equal without being sent. Only process 0 (`Cluster.writer`) touches the run's folder; it
reads a checkpoint on resume and sends the state to the others (`broadcast`), so the other hosts need
no shared filesystem.

A process that dies: jax.distributed's heartbeats notice it within `HEARTBEAT_S` (or
$MJX_FABLE_HEARTBEAT_S), and `watch`'s thread on every other process prints one line naming it and ends
that process (exit status `EXIT_PEER_LOST`); the run resumes from its last checkpoint (`--resume`, the
same number of processes).

    cl = cluster.initialize(coordinator="node0:7777", num_processes=2, process_id=0)   # explicit
    cl = cluster.initialize(auto=True)            # the launcher's environment (SLURM, Open MPI, ...)
    lo, hi = cl.part(n)                           # this process's rollouts of n
    full = cl.gather(local_tree, n)               # every process's parts, in order, on every process

Two ways to run a command over a cluster:
- **Every process runs the command** (`evolve`): the same code on every process, each evaluating its
  share of every generation (SPMD); the command's own code skips the writes on processes other than 0.
- **Process 0 leads, the others serve** (`reproduce`, `evaluate`): process 0 alone runs the command
  (its stages read and write the folder, draw the figures) inside `lead()`; the others wait in `serve()`.
  A function marked `@shared` that process 0 calls there (a test's rollouts, a study's evolution) is sent
  to them first, through jax.distributed's key-value store (pickled: the processes of one cluster trust
  each other), and every process runs it, each its share of its rollouts; when the command ends, process
  0 tells them to stop with its exit status. The others need no shared filesystem: a shared call carries
  its data (genomes, configs), never a path to read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import pickle
import sys
import threading
import time
from typing import Callable

import jax
import numpy as np
from jax._src import distributed as jax_distributed  # its coordination client: the only handle on liveness
from jax.experimental import multihost_utils

from mjx_fable import files
from mjx_fable.errors import EXIT_PEER_LOST, ClusterError, ConfigError, FileError, PeerLost  # noqa: F401  (re-exported)

HEARTBEAT_S = 20  # seconds without a heartbeat before a process counts as dead (jax.distributed)
HEARTBEAT_ENV = "MJX_FABLE_HEARTBEAT_S"  # overrides HEARTBEAT_S (an integer >= 2; tests use a short one)
WATCH_EVERY_S = 2.0  # how often the watchdog asks which processes are alive


@dataclasses.dataclass(frozen=True)
class Cluster:
    """Where this process stands: process `process_id` of `num_processes` (1: a run on its own)."""

    num_processes: int = 1
    process_id: int = 0

    @property
    def active(self) -> bool:
        return self.num_processes > 1

    @property
    def writer(self) -> bool:
        """Whether this process writes the run's files (process 0)."""
        return self.process_id == 0

    def part(self, n: int) -> tuple[int, int]:
        """This process's contiguous share [lo, hi) of n items: ceil(n / N) each, the last ones shorter
        (possibly empty)."""
        chunk = self.chunk(n)
        lo = min(n, self.process_id * chunk)
        return lo, min(n, lo + chunk)

    def chunk(self, n: int) -> int:
        """The size every process's share is padded to (`gather` needs equal shapes)."""
        return -(-n // self.num_processes)

    def gather(self, tree, n: int, what: str = "the generation's results"):
        """Every process's share of a pytree with leading axis `chunk(n)` (padded), concatenated in process
        order and cut to n, on every process (numpy); `what` names it in the line of a lost process."""
        if not self.active:
            return jax.tree.map(lambda a: np.asarray(a)[:n], tree)
        files.fault("cluster:gather")  # the test hook (files.FAULT_ENV): a process killed before its share is sent
        full = self._exchange(what, lambda: multihost_utils.process_allgather(tree, tiled=True))
        return jax.tree.map(lambda a: np.asarray(a)[:n], full)

    def broadcast(self, tree):
        """Process 0's pytree of arrays (numpy or JAX, typed PRNG keys included) on every process."""
        if not self.active:
            return tree
        leaves, treedef = jax.tree.flatten(tree)
        is_key = [isinstance(a, jax.Array) and jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key) for a in leaves]
        raw = [np.asarray(jax.random.key_data(a)) if k else np.asarray(a) for a, k in zip(leaves, is_key)]
        got = self._exchange("process 0's state", lambda: multihost_utils.broadcast_one_to_all(raw, is_source=self.writer))
        out = [jax.random.wrap_key_data(jax.numpy.asarray(a)) if k else np.asarray(a) for a, k in zip(got, is_key)]
        return jax.tree.unflatten(treedef, out)

    def _exchange(self, what: str, call):
        """A collective; a peer that went away mid-way (gloo: connection closed) is one PeerLost line."""
        try:
            return call()
        except Exception as e:  # noqa: BLE001 - jax raises ValueError / JaxRuntimeError with gloo's message
            with _report:  # this thread says it; the watchdog stays quiet
                _finishing.set()
            first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
            raise PeerLost(f"process {self.process_id} of {self.num_processes}: another process went away while "
                           f"exchanging {what} ({first})") from None


LOCAL = Cluster()
TASK_KEY = "mjx-fable/task/{}"  # process 0's n-th call to the serving processes (the key-value store)
WAIT_SLICE_MS = 2000  # a serving process waits for its next call in slices (a Ctrl-C is seen between them)
RESUME_HINT = "resume the run with --resume and {n} processes (its last checkpoint is kept)"  # (evolve's)
# Process 0 inside `lead`: .on, .sent (calls sent), .depth (shared calls open), .broken. Ambient on purpose:
# the shared calls sit deep in a command's stages, which know nothing of the cluster they run on.
_lead = threading.local()
_finishing = threading.Event()  # set once every process has reached `finish`, or the main thread reports a
# lost peer itself: the watchdog stands down (under _report, so that one line is printed, not two)
_report = threading.Lock()
FINISH_TIMEOUT_S = 3600  # how long a process that is done waits for the others (process 0 still writing)


def current() -> Cluster:
    """The cluster this process joined (`initialize`): jax.distributed's own record of it (LOCAL when it
    was never started: one process)."""
    if jax_distributed.global_state.client is None:
        return LOCAL
    return Cluster(jax.process_count(), jax.process_index())


def check_args(coordinator: str | None, num_processes: int | None, process_id: int | None) -> None:
    """ClusterError naming the option unless the explicit options are all given and consistent."""
    given = {"--coordinator": coordinator, "--num-processes": num_processes, "--process-id": process_id}
    missing = [k for k, v in given.items() if v is None]
    if missing and len(missing) < 3:
        raise ClusterError(f"{', '.join(missing)}: needed with {', '.join(k for k in given if k not in missing)} "
                           "(give all three, or --distributed for the launcher's environment)")
    if missing:
        return
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ClusterError(f"--coordinator: expected HOST:PORT (process 0's address), got {coordinator!r}")
    if num_processes < 1:
        raise ClusterError(f"--num-processes: must be >= 1, got {num_processes}")
    if not 0 <= process_id < num_processes:
        raise ClusterError(f"--process-id: must lie in [0, {num_processes}), got {process_id}")


def heartbeat_s() -> int:
    """HEARTBEAT_S, or MJX_FABLE_HEARTBEAT_S; ClusterError naming the variable when it is malformed."""
    text = os.environ.get(HEARTBEAT_ENV, "").strip()
    if not text:
        return HEARTBEAT_S
    if not text.isdigit() or int(text) < 2:
        raise ClusterError(f"{HEARTBEAT_ENV}: expected whole seconds >= 2, got {text!r}")
    return int(text)


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               auto: bool = False, resume_hint: str = RESUME_HINT) -> Cluster:
    """Join the cluster (jax.distributed.initialize) before anything touches a JAX device, and start the
    watchdog. Explicit: all of coordinator / num_processes / process_id; `auto`: the launcher's
    environment (jax's cluster detection: SLURM, Open MPI, ...). A 1-process cluster stays LOCAL.
    CPU collectives go over gloo; the runtime is made recoverable so a peer's death reaches `watch`
    instead of aborting this process mid-write. `resume_hint`: how the command continues after a lost
    process ("{n}": the number of processes), for the watchdog's line."""
    check_args(coordinator, num_processes, process_id)
    heartbeat = heartbeat_s()
    if not auto and coordinator is None:
        return LOCAL
    if not auto and num_processes == 1:
        return LOCAL
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.config.update("jax_enable_recoverability", True)
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id, heartbeat_timeout_seconds=heartbeat,
                                   initialization_timeout=120)
    except (RuntimeError, ValueError) as e:  # e.g. no launcher found, the coordinator unreachable
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        where = f"at {coordinator}" if coordinator else ("described by the launcher's environment (run the command "
                                                         "under srun or mpirun, or give --coordinator, --num-processes "
                                                         "and --process-id)")
        raise ClusterError(f"could not join the cluster {where}: {first[:300]}") from None
    cl = current()
    if cl.active:
        watch(cl, resume_hint=resume_hint)
    return cl


def shared(fn: Callable) -> Callable:
    """Mark `fn` as a call every process of a led command makes (module docstring): called by process 0
    inside `lead`, it is first sent to the serving processes, which run it too. Its arguments must be
    picklable data (callables among them, e.g. a progress display, reach the others as None); its
    rollouts are split over the processes by the code it calls (experiments.evaluate_rollouts, the
    evolution's generations). Anywhere else (one process, or every process running the command) it is
    `fn` itself."""
    name = (fn.__module__, fn.__qualname__)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if not getattr(_lead, "on", False) or _lead.depth:
            return fn(*args, **kwargs)
        _send(("call", name, _without_callables(args), _without_callables(kwargs)))
        _lead.depth += 1
        try:
            return fn(*args, **kwargs)
        except BaseException:
            _lead.broken = True  # the others may be inside this call's exchanges: no "stop" can reach them
            raise
        finally:
            _lead.depth -= 1

    call.shared_call = True  # what `serve` runs, and nothing else
    return call


def _without_callables(obj):
    if isinstance(obj, tuple):
        return tuple(None if callable(a) else a for a in obj)
    return {k: None if callable(v) else v for k, v in obj.items()}


def _send(message) -> None:
    """Process 0: the next message to the serving processes."""
    client = jax_distributed.global_state.client
    data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    cl = current()
    try:
        client.key_value_set_bytes(TASK_KEY.format(_lead.sent), data)
    except Exception as e:  # noqa: BLE001 - the coordination service's error, as one line
        raise PeerLost(f"process 0 of {cl.num_processes}: could not reach the other processes "
                       f"({(str(e).splitlines() or [type(e).__name__])[0][:200]})") from None
    _lead.sent += 1


@contextlib.contextmanager
def lead(cl: Cluster | None = None):
    """Process 0's side of a led command (module docstring): the @shared calls inside are sent to the
    serving processes; when the block ends they are told to stop with its status (0, or the status of
    the error leaving it: 130 for a Ctrl-C, 2 for a ConfigError and the like, 1 otherwise). An error
    inside a shared call sends nothing: the others may be waiting in its exchanges, and they stop when
    process 0 has gone (its watchdog line)."""
    cl = current() if cl is None else cl
    if not cl.active or not cl.writer:
        raise ClusterError("lead(): process 0 of a cluster only")
    _lead.on, _lead.sent, _lead.depth, _lead.broken = True, 0, 0, False
    status = 0
    try:
        yield
    except KeyboardInterrupt:
        status = 130
        raise
    except (ConfigError, FileError, FileNotFoundError, FileExistsError, ClusterError) as e:  # the CLI's one-line errors
        status = EXIT_PEER_LOST if isinstance(e, PeerLost) else 2
        raise
    except BaseException:
        status = 1
        raise
    finally:
        _lead.on = False
        if not _lead.broken and status != EXIT_PEER_LOST:
            try:
                _send(("stop", status))
            except PeerLost:
                pass  # the others have gone already (the watchdog has said so)


def serve(cl: Cluster | None = None) -> int:
    """The serving processes' side of a led command (module docstring): run every call process 0 sends,
    in order, until it says stop; returns its exit status. An error in a call leaves this process (its
    line is printed where this process prints); process 0 then stops at its next exchange."""
    cl = current() if cl is None else cl
    client = jax_distributed.global_state.client
    n = 0
    while True:
        message = pickle.loads(_receive(client, TASK_KEY.format(n)))
        n += 1
        if message[0] == "stop":
            return int(message[1])
        _, (module, qualname), args, kwargs = message
        fn = sys.modules.get(module)
        for part in qualname.split("."):
            fn = getattr(fn, part, None)
        if not getattr(fn, "shared_call", False):
            raise ClusterError(f"process {cl.process_id}: process 0 sent a call of {module}.{qualname}, which is not "
                               "a shared call of this mjx_fable (are all processes running the same version?)")
        fn.__wrapped__(*args, **kwargs)


def _receive(client, key: str) -> bytes:
    """Wait for process 0's message under `key` (in slices: the watchdog ends this process if process 0
    dies meanwhile)."""
    while True:
        try:
            return client.blocking_key_value_get_bytes(key, WAIT_SLICE_MS)
        except Exception as e:  # noqa: BLE001 - DEADLINE_EXCEEDED: not sent yet
            if "DEADLINE_EXCEEDED" not in str(e) and "deadline" not in str(e).lower():
                raise


def watch(cl: Cluster, every_s: float = WATCH_EVERY_S, resume_hint: str = RESUME_HINT) -> threading.Thread:
    """A daemon thread that asks the coordination service which processes are alive every `every_s` s
    (a barrier among the live ones) and, once one has stopped sending heartbeats, prints one line and
    ends this process with EXIT_PEER_LOST."""
    everyone = list(range(cl.num_processes))

    def loop():
        client = jax_distributed.global_state.client
        while True:
            try:
                alive = set(client.get_live_nodes(everyone))
            except Exception as e:  # the coordinator itself went away (process 0 died)
                lost, why = [0], f"(the coordinator) stopped answering ({str(e).splitlines()[0][:120]})"
            else:
                lost, why = sorted(set(everyone) - alive), "stopped sending heartbeats"
            if _finishing.is_set():
                return
            if lost:
                with _report:  # one line: the main thread may be saying it already (Cluster._exchange)
                    if _finishing.is_set():
                        return
                    print(f"mjx-fable: error: process {', '.join(map(str, lost))} of {cl.num_processes} {why}; "
                          f"process {cl.process_id} stops too; {resume_hint.format(n=cl.num_processes)}", file=sys.stderr, flush=True)
                    os._exit(EXIT_PEER_LOST)
            time.sleep(every_s)

    thread = threading.Thread(target=loop, name="mjx-fable-cluster-watch", daemon=True)
    thread.start()
    return thread


def stand_down() -> None:
    """This process is leaving on an error it has printed (or was told to stop): the watchdog stays quiet
    from now on (the others' going away is no news then)."""
    with _report:
        _finishing.set()


def finish(status: int = 0, cl: Cluster | None = None) -> None:
    """The end of a command that succeeded: wait until every process is done (process 0 may still be
    writing its files), then stand the watchdog down, so that a process leaving first is not taken for a
    dead one. A process other than 0 then leaves with `status` at once (see below)."""
    cl = current() if cl is None else cl
    if not cl.active:
        return
    try:
        jax_distributed.global_state.client.wait_at_barrier("mjx-fable-finish", FINISH_TIMEOUT_S * 1000)
    except Exception as e:  # noqa: BLE001 - a process that died after its part: the watchdog has said so
        raise PeerLost(f"process {cl.process_id} of {cl.num_processes}: finished, but not every other process "
                       f"did ({(str(e).splitlines() or [type(e).__name__])[0][:200]})") from None
    finally:
        _finishing.set()
    if not cl.writer:
        # Leave without jax.distributed's own shutdown: its disconnect races process 0's service going
        # away and then aborts this process (measured). Process 0 ends the cluster when it exits.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
