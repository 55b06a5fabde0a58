"""Every file mjx_fable writes and reads back goes through here: atomic, versioned, checked.

Writing
  - `atomic_write`: the bytes go to `<name>.tmp`, are flushed and fsynced, then `os.replace`d onto the
    name (and the folder fsynced), so a kill at any moment leaves the old file or the new one, never part
    of one. A failed write (full disk, no permission) removes the temporary file, leaves the old file as
    it was and raises `FileError` naming the file.
  - `append_line`: one JSON line appended, flushed and fsynced (the logs). A kill in mid-line leaves a cut
    last line, which the readers of a resumed run drop (`read_jsonl(..., cut_last_ok=True)`).
  - `save_npz`: arrays with the format version and a SHA-256 of every array's name, dtype, shape and
    bytes; the written file is read back and verified before it replaces the old one, and with
    `keep_previous` the old one is kept as `<stem>.prev.npz` (checkpoints: one bad file never loses the
    run; `load_npz(..., fallback=True)` falls back to it and says so).
  - `check_writable(folder)`: create the folder and a probe file before anything expensive (compiling).
  - `folder_lock(folder)`: an exclusive OS lock (`flock`) on an output folder for a command's whole life;
    a second writer is refused with a message naming the holder. The kernel drops the lock when its
    process dies, so a killed run leaves no stale lock.
  - `check_replaceable(path, force)`: an output file named on the command line never replaces a file
    of a run or study without `--force`.

Reading
  A missing, empty, truncated, binary, wrong-kind, newer-format or pickled file raises `FileError` with
  one line naming the file and the problem; the CLI prints it and exits with status 2. Nothing is
  overwritten on the way.

Versions
  Every JSON document, JSON-lines row, YAML file and npz the tool writes carries `format_version`
  (`FORMAT_VERSION`). A file of a newer format is refused; a file without the key is format 0 (written
  before versions existed) and is read when its structure checks pass. CSV tables stay plain for
  spreadsheets: they are covered by the version of the `stages.json` that lists them.

Fault injection (tests)
  `MJX_FABLE_FAULT=point[@n][,point[@n]...]` kills the process (SIGKILL) the n-th time (default first)
  execution reaches `point`. Points: `<kind>:partial` (half the bytes written, then killed),
  `<kind>:written` (temporary file complete, not yet in place), `<kind>:previous` (old checkpoint moved to
  .prev, new one not yet in place), `<kind>:replaced` / `<kind>:appended` (the write is done); `<kind>` is
  the file's name without suffix (checkpoint, generations, individuals, best_genome, stages, ...);
  `cluster:gather` (a process of a run over several, before it sends its share of a generation).
"""

from __future__ import annotations

import collections
import contextlib
import errno
import fcntl
import hashlib
import io
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from mjx_fable.errors import FileError, NewerFormatError  # noqa: F401 (re-exported: files.FileError)

FORMAT_VERSION = 1
VERSION_KEY = "format_version"
_CHECKSUM = "__sha256__"
_NPZ_VERSION = "__format_version__"
FAULT_ENV = "MJX_FABLE_FAULT"




# ---------------------------------------------------------------------------------------------
# Fault hooks


_fault_counts: collections.Counter = collections.Counter()


def _kill() -> None:  # replaced by in-process tests
    os.kill(os.getpid(), signal.SIGKILL)


def fault_spec() -> list[tuple[str, int]]:
    """MJX_FABLE_FAULT parsed: [(point, n)]; FileError naming the variable when it is malformed (the CLI
    checks it before a command runs, so a typo never surfaces in the middle of a write)."""
    spec = os.environ.get(FAULT_ENV, "")
    out = []
    for item in spec.split(",") if spec.strip() else ():
        name, at, nth = item.strip().partition("@")
        if not name or (at and not nth.strip().isdigit()) or (nth.strip() and int(nth) < 1):
            raise FileError(f"{FAULT_ENV}: expected point[@n][,point[@n]...] with n >= 1 (a test hook), got {spec!r}")
        out.append((name, int(nth) if nth.strip() else 1))
    return out


def _armed(point: str) -> bool:
    if not os.environ.get(FAULT_ENV, ""):
        return False
    _fault_counts[point] += 1
    return any(name == point and _fault_counts[point] == nth for name, nth in fault_spec())


def fault(point: str) -> None:
    """The test hook at `point` (module docstring); nothing unless MJX_FABLE_FAULT names it."""
    if _armed(point):
        _kill()


def kind_of(path: Path) -> str:
    name = Path(path).name
    return name.split(".", 1)[0]


# ---------------------------------------------------------------------------------------------
# Writing


_open = open  # replaced by tests that fill the disk


def why(e: OSError) -> str:
    """An OSError's reason as one phrase (its strerror, e.g. "No space left on device")."""
    return e.strerror or type(e).__name__


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _write_durably(f, data, kind: str) -> None:
    """Write `data` (bytes or str) to the open file `f` and fsync it; the `<kind>:partial` fault point
    writes half of it first and kills the process."""
    if _armed(f"{kind}:partial"):
        f.write(data[: len(data) // 2])
        f.flush()
        os.fsync(f.fileno())
        _kill()
    f.write(data)
    f.flush()
    os.fsync(f.fileno())


def _make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FileError(f"cannot create folder {path.parent}: {why(e)}") from None


def _write_tmp(path: Path, data: bytes, kind: str) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with _open(tmp, "wb") as f:
            _write_durably(f, data, kind)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        hint = "; the disk is full" if e.errno == errno.ENOSPC else ""
        raise FileError(f"cannot write {path}: {why(e)}{hint} (the previous version, if any, is unchanged)") from None
    return tmp


def atomic_write(path: str | Path, data: bytes | str, kind: str | None = None) -> None:
    """Write `data` to `path` all or nothing (module docstring); `kind` names its fault points
    (default: the file's stem)."""
    path = Path(path)
    kind = kind or kind_of(path)
    _make_parent(path)
    tmp = _write_tmp(path, data.encode() if isinstance(data, str) else data, kind)
    fault(f"{kind}:written")
    try:
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise FileError(f"cannot write {path}: {why(e)}") from None
    _fsync_dir(path.parent)
    fault(f"{kind}:replaced")


def _strict(v):
    """Strict JSON: NaN and infinities become null (the readers turn null back into NaN)."""
    if isinstance(v, float):
        return v if np.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _strict(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_strict(x) for x in v]
    return v


def versioned(doc: dict) -> dict:
    """`doc` with the format version as its first key, in strict JSON (non-finite numbers as null)."""
    return _strict({VERSION_KEY: FORMAT_VERSION, **{k: v for k, v in doc.items() if k != VERSION_KEY}})


def write_json(path: str | Path, doc: dict, indent: int | None = 2) -> None:
    atomic_write(path, json.dumps(versioned(doc), indent=indent, allow_nan=False) + "\n")


def append_line(path: str | Path, row: dict) -> None:
    """Append one versioned JSON line, flushed to disk."""
    path = Path(path)
    kind = kind_of(path)
    line = json.dumps(versioned(row), allow_nan=False) + "\n"
    try:
        with _open(path, "a") as f:
            _write_durably(f, line, kind)
    except OSError as e:
        hint = "; the disk is full" if e.errno == errno.ENOSPC else ""
        raise FileError(f"cannot append to {path}: {why(e)}{hint}") from None
    fault(f"{kind}:appended")


def write_lines(path: str | Path, rows: Iterable[dict]) -> None:
    """Replace a JSON-lines file atomically with these rows (e.g. a log trimmed on resume)."""
    atomic_write(path, "".join(json.dumps(versioned(r), allow_nan=False) + "\n" for r in rows))


def check_writable(folder: str | Path) -> Path:
    """Create `folder` if needed and prove a file can be written in it; FileError otherwise."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise FileError(f"output folder {folder} cannot be created: {why(e)}") from None
    if not folder.is_dir():
        raise FileError(f"output folder {folder} is not a folder")
    probe = folder / f".mjx_fable_write_probe_{os.getpid()}"
    try:
        with _open(probe, "wb") as f:
            f.write(b"ok")
            f.flush()
            os.fsync(f.fileno())
    except OSError as e:
        raise FileError(f"output folder {folder} is not writable: {why(e)}") from None
    finally:
        try:  # (on a read-only file system removing the probe fails too: the error above is the one to tell)
            probe.unlink(missing_ok=True)
        except OSError:
            pass
    return folder


def check_output_file(path: str | Path, flag: str, force: bool = False) -> Path:
    """An output file named on the command line (`flag`), checked before any work: not empty, not a folder,
    not a file of a run or study without `force` (check_replaceable), its folder writable."""
    if not str(path).strip():
        raise FileError(f"{flag}: an empty path")
    path = Path(path)
    if path.is_dir():
        raise FileError(f"{flag} {path}: is a folder; name a file")
    check_replaceable(path, force)
    check_writable(path.parent)
    return path


LOCK_FILE = ".mjx_fable.lock"


def _holder(fd: int) -> str:
    """Who holds a lock, from the lock file's text (written by its holder just after it took the lock)."""
    try:
        doc = json.loads(os.pread(fd, 4096, 0).decode("utf-8"))
        return f"pid {doc['pid']}: {doc['command']}, since {doc['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "a process that is just starting"


def _held_by_another(lock: Path) -> str | None:
    """The holder of the lock file `lock` when another process holds it (None: free, gone, or this process's)."""
    try:
        fd = os.open(lock, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return None  # free (released at once by the close below)
    except OSError as e:
        if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
            return None
        try:
            if json.loads(os.pread(fd, 4096, 0).decode("utf-8")).get("pid") == os.getpid():
                return None  # this process holds it (a study writing its own evolution)
        except (OSError, ValueError, AttributeError):
            pass
        return _holder(fd)
    finally:
        os.close(fd)


def _check_nested(folder: Path) -> None:
    """FileError when another process writes a folder that contains `folder` or lies inside it (two levels
    down: a study's evolution, a sweep's arms): one writer per tree, not only per folder."""
    folder = folder.absolute()
    for above in folder.parents:
        who = _held_by_another(above / LOCK_FILE)
        if who is not None:
            raise FileError(f"output folder {folder} lies inside {above}, which another mjx-fable process is writing "
                            f"({who}); wait for it to finish or choose a folder outside it")
    for lock in (*folder.glob(f"*/{LOCK_FILE}"), *folder.glob(f"*/*/{LOCK_FILE}")):
        who = _held_by_another(lock)
        if who is not None:
            raise FileError(f"output folder {folder} holds {lock.parent}, which another mjx-fable process is writing "
                            f"({who}); wait for it to finish or choose another folder")


@contextlib.contextmanager
def folder_lock(folder: str | Path, command: str | None = None):
    """Hold an exclusive lock on the output folder `folder` (created if needed) while the block runs.

    The lock is `fcntl.flock` on `folder/.mjx_fable.lock`, which holds the holder's pid, `command`
    (default: this process's command line) and start time; the file is removed on release. A folder
    another process holds raises FileError naming the folder and the holder, and so does a folder inside one
    another process holds, or one holding such a folder (`_check_nested`). The kernel drops a
    flock when its process dies, so a killed process never leaves a stale lock (its lock file stays
    until the next holder's release). Locks are per open file: do not nest two on one folder."""
    _check_nested(Path(folder))  # before the folder is created
    created = not Path(folder).exists()
    folder = check_writable(folder)
    path = folder / LOCK_FILE
    while True:
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise FileError(f"output folder {folder}: cannot create its lock file {path.name}: {why(e)}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            held = e.errno in (errno.EWOULDBLOCK, errno.EAGAIN)
            who = _holder(fd) if held else ""
            os.close(fd)
            if held:
                raise FileError(f"output folder {folder} is in use by another mjx-fable process ({who}); wait for it "
                                "to finish or choose another folder") from None
            raise FileError(f"output folder {folder} cannot be locked: {why(e)}") from None
        # The previous holder removes the file on release: if that happened between our open and our
        # lock, we hold a lock on a file no longer in the folder; take the one that is.
        try:
            same = os.path.samestat(os.fstat(fd), os.stat(path))
        except OSError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        me = command or " ".join([Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python", *sys.argv[1:]])
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps({"pid": os.getpid(), "command": me,
                                  "since": time.strftime("%Y-%m-%d %H:%M:%S")}).encode(), 0)
        yield path
    finally:
        try:
            path.unlink()  # while still locked: nobody else can hold this file now
        except OSError:
            pass
        os.close(fd)
        if created:  # a command refused before it wrote anything leaves no empty folder behind
            with contextlib.suppress(OSError):
                folder.rmdir()  # (only if empty)


# Files whose presence makes a folder a run (`evolve`), a sweep, a study (`reproduce`) or a comparison
# (`compare`).
RUN_MARKERS = ("config.yaml", "sweep.yaml", "generations.jsonl", "checkpoint.npz", "study.yaml", "stages.json",
               "compare.json")


def run_folder_of(path: str | Path) -> Path | None:
    """The run, study or comparison folder that the file `path` lies in (its folder or the one above, e.g. a
    study's grid/ or a comparison's figures/), or None."""
    for folder in list(Path(path).absolute().parents)[:2]:
        if any((folder / m).is_file() for m in RUN_MARKERS):
            return folder
    return None


def check_replaceable(path: str | Path, force: bool = False, flag: str = "--force") -> None:
    """Refuse (FileError) to replace an existing file of a run or study (`run_folder_of`) unless `force`."""
    path = Path(path)
    if force or not path.exists():
        return
    folder = run_folder_of(path)
    if folder is not None:
        raise FileError(f"{path} exists in the run or study folder {folder}; it is never replaced unless you pass "
                        f"{flag} (or write to another file)")


# ---------------------------------------------------------------------------------------------
# Reading


def read_bytes(path: str | Path, what: str) -> bytes:
    path = Path(path)
    if not path.exists():
        raise FileError(f"{what} {path}: not found")
    if not path.is_file():
        raise FileError(f"{what} {path}: not a file")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise FileError(f"{what} {path}: cannot be read ({why(e)})") from None
    if not data.strip():
        raise FileError(f"{what} {path}: is empty")
    return data


def read_text(path: str | Path, what: str) -> str:
    data = read_bytes(path, what)
    if b"\x00" in data:
        raise FileError(f"{what} {path}: is binary, not text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FileError(f"{what} {path}: is not UTF-8 text (byte {e.start})") from None


def check_version(doc: Any, path: Path, what: str) -> int:
    """The document's format version (0 when absent); FileError for a newer or malformed one."""
    if not isinstance(doc, dict) or VERSION_KEY not in doc:
        return 0
    v = doc[VERSION_KEY]
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise FileError(f"{what} {path}: {VERSION_KEY} {v!r} is not a version number")
    if v > FORMAT_VERSION:
        raise NewerFormatError(f"{what} {path}: written in format {v} by a newer mjx_fable; this one reads formats up "
                               f"to {FORMAT_VERSION} (upgrade mjx_fable)")
    return v


def _json(text: str, path: Path, what: str, line: int | None = None):
    """json.loads, with a document nested too deeply for Python's recursion one FileError (never a traceback)."""
    try:
        return json.loads(text)
    except RecursionError:
        where = f" line {line}" if line is not None else ""
        raise FileError(f"{what} {path}:{where} nested too deeply (not written by mjx_fable)") from None


def read_json(path: str | Path, what: str, keys: Iterable[str] = ()) -> dict:
    """A JSON object the tool wrote, checked: parseable, a mapping, a known format, holding `keys`."""
    path = Path(path)
    text = read_text(path, what)
    try:
        doc = _json(text, path, what)
    except json.JSONDecodeError as e:
        cut = " (cut off?)" if e.pos >= len(text.rstrip()) - 1 else ""
        raise FileError(f"{what} {path}: not JSON at line {e.lineno} column {e.colno}{cut}") from None
    if not isinstance(doc, dict):
        raise FileError(f"{what} {path}: expected a JSON object, found {type(doc).__name__}")
    check_version(doc, path, what)
    missing = [k for k in keys if k not in doc]
    if missing:
        raise FileError(f"{what} {path}: lacks {', '.join(missing)} (not written by mjx_fable, or another kind of file)")
    return doc


def read_jsonl(path: str | Path, what: str, keys: Iterable[str] = (), cut_last_ok: bool = False) -> list[dict]:
    """The rows of a JSON-lines log, checked like read_json per row. With `cut_last_ok` an unparseable
    last line (a kill in mid-write) is dropped; anywhere else it is an error naming the line."""
    path = Path(path)
    if not path.is_file():
        raise FileError(f"{what} {path}: not found")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise FileError(f"{what} {path}: cannot be read ({why(e)})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FileError(f"{what} {path}: is not UTF-8 text (byte {e.start})") from None
    lines = text.split("\n")
    complete = text.endswith("\n") or not text
    rows, keys = [], tuple(keys)
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        last = i == len(lines) - 1 or (i == len(lines) - 2 and not lines[-1])
        try:
            row = _json(line, path, what, i + 1)
            if not isinstance(row, dict):
                raise ValueError
        except FileError:
            raise
        except ValueError:
            if cut_last_ok and last:
                break
            cut = " (cut off: the run was interrupted while writing it)" if last and not complete else ""
            raise FileError(f"{what} {path}: line {i + 1} is not a JSON object{cut}") from None
        check_version(row, path, what)
        missing = [k for k in keys if k not in row]
        if missing:
            raise FileError(f"{what} {path}: line {i + 1} lacks {', '.join(missing)}")
        rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# npz: checksummed, versioned, no pickle


def _digest(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, v in arrays.items():
        if v.dtype == object:
            raise TypeError(f"array {k}: object arrays are never written (they would need pickle)")
    payload = {**arrays, _NPZ_VERSION: np.asarray(FORMAT_VERSION)}
    payload[_CHECKSUM] = np.asarray(_digest(payload))
    buf = io.BytesIO()
    np.savez(buf, **payload)
    return buf.getvalue()


def previous_path(path: Path) -> Path:
    return path.with_name(path.name[: -len(".npz")] + ".prev.npz") if path.name.endswith(".npz") else path.with_name(path.name + ".prev")


def save_npz(path: str | Path, arrays: dict[str, np.ndarray], keep_previous: bool = False) -> None:
    """Write arrays (module docstring); verified before it replaces the old file, which with
    `keep_previous` stays as `previous_path(path)`."""
    path = Path(path)
    kind = kind_of(path)
    _make_parent(path)
    tmp = _write_tmp(path, _npz_bytes(arrays), kind)
    try:
        _read_npz(tmp, "written file")
    except FileError as e:
        tmp.unlink(missing_ok=True)
        raise FileError(f"cannot write {path}: the written file does not read back ({e}); "
                        "the previous version is unchanged") from None
    fault(f"{kind}:written")
    try:
        if keep_previous and path.is_file():
            os.replace(path, previous_path(path))
            fault(f"{kind}:previous")
        os.replace(tmp, path)
    except OSError as e:
        raise FileError(f"cannot write {path}: {why(e)}") from None
    _fsync_dir(path.parent)
    fault(f"{kind}:replaced")


def _read_npz(path: Path, what: str) -> dict[str, np.ndarray]:
    data = read_bytes(path, what)
    if not data.startswith(b"PK"):
        raise FileError(f"{what} {path}: not an npz archive (garbage or another kind of file)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except ValueError as e:
        if "pickle" in str(e).lower() or "object" in str(e).lower():
            raise FileError(f"{what} {path}: holds pickled (object) data, which mjx_fable never writes "
                            "and will not load") from None
        raise FileError(f"{what} {path}: unreadable npz ({e})") from None
    except Exception as e:  # zipfile.BadZipFile, EOFError, OSError, zlib.error: truncated or damaged
        raise FileError(f"{what} {path}: truncated or damaged ({type(e).__name__}: {e})") from None
    version = int(arrays.pop(_NPZ_VERSION)) if _NPZ_VERSION in arrays else 0
    if version > FORMAT_VERSION:
        raise NewerFormatError(f"{what} {path}: written in format {version} by a newer mjx_fable; this one reads "
                               f"formats up to {FORMAT_VERSION} (upgrade mjx_fable; it is never overwritten)")
    if _CHECKSUM in arrays:
        stored = str(arrays.pop(_CHECKSUM))
        if _digest({**arrays, _NPZ_VERSION: np.asarray(version)}) != stored:
            raise FileError(f"{what} {path}: checksum mismatch (the file was damaged after it was written)")
    elif version > 0:
        raise FileError(f"{what} {path}: format {version} without its checksum (damaged)")
    return arrays


def load_npz(path: str | Path, what: str, fallback: bool = False,
             warn: Callable[[str], None] | None = None) -> tuple[dict[str, np.ndarray], Path]:
    """(arrays, the file they came from). With `fallback`, an unreadable or missing file falls back to
    `previous_path(path)`, and `warn` is told why; a file of a newer format never does (NewerFormatError:
    going on from the previous one would overwrite it)."""
    path = Path(path)
    try:
        return _read_npz(path, what), path
    except NewerFormatError:
        raise
    except FileError as e:
        prev = previous_path(path)
        if not fallback or not prev.is_file():
            raise
        arrays = _read_npz(prev, what)
        if warn is not None:
            warn(f"{e}; using the previous one, {prev}")
        return arrays, prev
