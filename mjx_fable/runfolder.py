"""What an evolution leaves in its folder, and how it is continued.

A run folder (`mjx-fable evolve --out`) holds `config.yaml` (the resolved config), `generations.jsonl`
(one line per generation), `individuals.jsonl` (every individual as scored), `best_genome.json`
(readable physical parameters), `checkpoint.npz` (strategy states, key and generation count, replaced
atomically after every generation) and, once the run ends, `fitness.png` + `fitness.csv`. A sweep's
folder holds `sweep.yaml`, the one checkpoint and a folder per arm with the same files.

Here: the checkpoint (plain npz by tree path, checksummed, with the run's identity), the checks before
a fresh run or a resume (`check_saved`, `check_resume`), the logs' rows and their trimming on resume,
the readers of the individuals log, and the fitness figure. A state here is an `evolve.EvoState` (a
NamedTuple of arrays with a PRNG `key`), or {arm: EvoState} for a sweep; a log an `evolve.GenLog`.
"""

import dataclasses
import hashlib
import json
import sys
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mjx_fable import cluster
from mjx_fable import config as config_lib
from mjx_fable import files, genome, plots
from mjx_fable import problem as problem_lib

# ---------------------------------------------------------------------------------------------
# Checkpoints: plain npz (arrays by tree path) + json counters; no pickle.


def _flatten(tree) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def _unflatten(template, arrays: dict[str, np.ndarray], source: Path):
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for path, leaf in leaves:
        name = jax.tree_util.keystr(path)
        if name not in arrays:
            raise config_lib.ConfigError(
                f"checkpoint {source}: missing array {name}; it was written by another config or by an older "
                "mjx_fable whose state had other fields (start a fresh run)"
            )
        arr = arrays[name]
        if arr.shape != np.shape(leaf):
            raise config_lib.ConfigError(f"checkpoint {source}: {name} has shape {arr.shape}, expected {np.shape(leaf)}")
        out.append(jnp.asarray(arr, dtype=jnp.asarray(leaf).dtype))
    return jax.tree_util.tree_unflatten(treedef, out)


_GENERATION = "generations_done"


def _state_arrays(state: tuple, prefix: str = "") -> dict[str, np.ndarray]:
    return {prefix + k: v for k, v in _flatten(state._replace(key=jax.random.key_data(state.key))).items()}


CHECKPOINT_FILE = "checkpoint.npz"


def has_checkpoint(out: Path) -> bool:
    """Whether `out` holds a checkpoint (the newest or the kept previous one)."""
    npz = Path(out) / CHECKPOINT_FILE
    return npz.exists() or files.previous_path(npz).exists()


_IDENTITY = "run_identity"
_SEEDS = "run_seeds"
_PROCESSES = "processes"  # how many processes split the generations (mjx_fable.cluster); absent: 1


def run_identity(arms: list[tuple[str, config_lib.ExperimentConfig]]) -> str:
    """The identity a checkpoint carries: the SHA-256 of a run's resolved configs, (arm name, config) per
    arm ("" for a single run), with evolve.generations left out (a run extended by raising it stays the
    same run). A resume compares it with the folder's config.yaml / sweep.yaml, so another run's
    checkpoint (another seed or config), or a config edited after the run began, is refused instead of
    continued."""
    doc = [[name, config_lib.to_dict(cfg)] for name, cfg in arms]
    for _, d in doc:
        d["evolve"].pop("generations")
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def run_seeds(arms: list[tuple[str, config_lib.ExperimentConfig]]) -> list[int]:
    """evolve.seed of every arm, named beside the identity in a refusal."""
    return [cfg.evolve.seed for _, cfg in arms]


def save_checkpoint(out: Path, state: tuple | dict[str, tuple], generation: int,
                    identity: str | None = None, seeds: list[int] = ()) -> None:
    """One checksummed file: the state's arrays by tree path, the number of generations done and the
    run's identity (run_identity, run_seeds).

    `state` is one run's EvoState, or {arm name: EvoState} for a sweep (arrays prefixed "<arm>/"). The
    file is verified after writing; the one it replaces stays as checkpoint.prev.npz (files.save_npz).
    """
    states = state if isinstance(state, dict) else {"": state}
    arrays = {}
    for name, st in states.items():
        arrays.update(_state_arrays(st, f"{name}/" if name else ""))
    arrays[_GENERATION] = np.asarray(generation)
    arrays[_PROCESSES] = np.asarray(cluster.current().num_processes)
    if identity is not None:
        arrays[_IDENTITY] = np.asarray(identity)
        arrays[_SEEDS] = np.asarray(list(seeds), np.int64)
    files.save_npz(Path(out) / CHECKPOINT_FILE, arrays, keep_previous=True)


def warn(message: str) -> None:
    print(f"mjx-fable: warning: {message}", file=sys.stderr)


def note(message: str) -> None:
    print(f"mjx-fable: note: {message}", file=sys.stderr)


def load_checkpoint(out: Path, template: tuple | dict[str, tuple], warn: Callable[[str], None] = warn,
                    identity: str | None = None, seeds: list[int] = (), saved: Path | None = None,
                    ) -> tuple[tuple | dict[str, tuple], int, bool]:
    """Read `save_checkpoint`'s file into the structure of `template` (one EvoState or {arm: EvoState}):
    (state, generations done, whether it carried its run's identity). An unreadable newest checkpoint
    falls back to the previous one (`warn` says so); one of a newer format is refused (files.load_npz).
    With `identity`, a checkpoint of another run (run_identity of the config `saved` holds) is refused;
    one written before checkpoints carried an identity is read, with a warning."""
    npz = Path(out) / CHECKPOINT_FILE
    if not has_checkpoint(out):
        raise FileNotFoundError(f"--resume: no checkpoint in {out} (expected {CHECKPOINT_FILE})")
    arrays, used = files.load_npz(npz, "checkpoint", fallback=True, warn=warn)
    if _GENERATION not in arrays:
        raise config_lib.ConfigError(f"checkpoint {used}: no {_GENERATION} entry; not written by mjx-fable evolve")
    stored, stored_seeds = arrays.pop(_IDENTITY, None), arrays.pop(_SEEDS, None)
    ran_on, now = int(arrays.pop(_PROCESSES, 1)), cluster.current().num_processes
    if ran_on != now:
        raise files.FileError(
            f"checkpoint {used}: the run was started over {ran_on} process(es) and is resumed over {now}; resume it "
            f"over {ran_on} (--num-processes {ran_on}): how the rollouts are split over processes changes their "
            "float32 rounding, so another count would not continue the same run (docs/decisions.md, \"Many processes\")")
    if identity is not None and stored is None:
        warn(f"checkpoint {used} carries no run identity (written by an older mjx_fable): it cannot be checked "
             f"against {saved or 'the config'}")
    elif identity is not None and str(stored) != identity:
        theirs = "" if stored_seeds is None else f", evolve.seed {', '.join(map(str, stored_seeds.tolist()))}"
        raise files.FileError(
            f"checkpoint {used}: belongs to another run (config {str(stored)[:12]}{theirs}) than {saved or 'this one'} "
            f"(config {identity[:12]}, evolve.seed {', '.join(map(str, seeds))}): copied from another run, or the "
            "config edited after the run began; put the run's own files back, or start a fresh run elsewhere")
    templates = template if isinstance(template, dict) else {"": template}
    states = {}
    for name, tpl in templates.items():
        prefix = f"{name}/" if name else ""
        tmpl = tpl._replace(key=jax.random.key_data(tpl.key))
        mine = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)} if prefix else arrays
        state = _unflatten(tmpl, mine, used)
        states[name] = state._replace(key=jax.random.wrap_key_data(state.key))
    done = int(arrays[_GENERATION])
    return (states if isinstance(template, dict) else states[""]), done, stored is not None


def json_number(x) -> float | None:
    """A JSON number, or null for NaN/inf (strict JSON has no NaN)."""
    x = float(x)
    return x if np.isfinite(x) else None


def best_genome_doc(problem: problem_lib.Problem, state: tuple, done: int, scored: np.ndarray) -> dict:
    """best_genome.json after `done` generations: per run its best genome, its results and `generation`,
    the generation that scored it (`scored`, -1: none yet, null)."""
    runs = []
    for r in range(problem.cfg.evolve.n_runs):
        x = np.asarray(state.best_x[r], np.float64)  # the scored float32 values, exactly representable
        runs.append(
            {
                "run": r,
                "generation": int(scored[r]) if scored[r] >= 0 else None,
                "distance_m": json_number(state.best_distance[r]),
                "rmse_rad": json_number(state.best_rmse[r]),
                "rmse_window_rad": json_number(state.best_rmse_window[r]),
                "params": genome.as_dict(problem.gspec, x),
            }
        )
    return {
        "experiment": problem.cfg.name,
        "generations_done": done,
        "evolve_pid": problem.cfg.evolve.evolve_pid,
        "pid": config_lib.to_dict(problem.cfg.pid) if not problem.cfg.evolve.evolve_pid else "evolved",
        "runs": runs,
    }


class Arm(NamedTuple):
    """One evolution of a run folder: a single run (name "", files at the top) or one arm of a sweep."""

    name: str
    cfg: config_lib.ExperimentConfig
    folder: Path


def generations_of(cfg) -> int:
    return (cfg.arms[0][1] if isinstance(cfg, config_lib.SweepConfig) else cfg).evolve.generations


def with_generations(cfg, n: int):
    """`cfg` (an ExperimentConfig or a SweepConfig, every arm) with evolve.generations = n."""
    if isinstance(cfg, config_lib.SweepConfig):
        return dataclasses.replace(cfg, arms=tuple((a, with_generations(c, n)) for a, c in cfg.arms))
    return dataclasses.replace(cfg, evolve=dataclasses.replace(cfg.evolve, generations=n))


# Files that make a folder another kind of output than the one being started (a run, a sweep, a study).
_FOREIGN = {"config.yaml": ("sweep.yaml", "study.yaml", "stages.json", "compare.json"),
            "sweep.yaml": ("config.yaml", "study.yaml", "stages.json", "compare.json")}


def check_resume(out: Path, saved_file: Path, resume: bool, load_saved: Callable[[], object], wanted) -> bool:
    """Whether `out` may take this run: a fresh run needs a folder without a checkpoint (a folder whose run
    never checkpointed a generation holds nothing a resume would keep, and is started over) and without
    another kind of output; a resume needs the saved config to equal `wanted`, except that
    evolve.generations may be raised (then True: the saved config is rewritten with the new count)."""
    if not resume:
        if has_checkpoint(out):
            raise FileExistsError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        foreign = [n for n in _FOREIGN[saved_file.name] if (out / n).is_file()]
        if foreign:
            raise FileExistsError(f"{out} holds {foreign[0]} of another run, sweep or study; choose another --out")
        return False
    if not saved_file.is_file():
        raise FileNotFoundError(f"--resume: {saved_file} not found; nothing to resume in {out}")
    saved = load_saved()
    if saved == wanted:
        return False
    old, new = generations_of(saved), generations_of(wanted)
    if with_generations(saved, new) == wanted:
        if new > old:
            return True
        raise config_lib.ConfigError(f"--resume: evolve.generations can be raised on resume, not lowered "
                                     f"(saved in {saved_file}: {old}, asked: {new})")
    raise config_lib.ConfigError(
        f"--resume: the config differs from the one saved in {saved_file}; resume with the same config (or without "
        "--config/overrides, which loads the saved one); only evolve.generations may be raised"
    )


STUDY_FILE = "study.yaml"  # (study.records.STUDY_FILE: a study folder's marker)


def is_arm_folder(out: Path) -> bool:
    """Whether `out` is an arm folder of a sweep's output: its parent holds the sweep's sweep.yaml (naming
    `out` among its arms) and its checkpoint. (A config file named sweep.yaml beside a run is none.)"""
    saved = out.parent / SWEEP_FILE
    if not (saved.is_file() and has_checkpoint(out.parent)):
        return False
    try:
        return out.name in dict(config_lib.load_sweep(saved).arms)
    except config_lib.ConfigError:
        return False


def check_saved(out: Path, saved_file: Path, resume: bool, in_study: bool = False) -> None:
    """Before the lock creates the folder: a resume needs a saved config; a folder inside a study (its
    evolution, written only by `reproduce` itself: `in_study`) or an arm of a sweep (written with its
    sweep) is refused, fresh or resumed: an evolve there would change results the study or the sweep
    has already used."""
    out_abs = Path(out).absolute()
    for above in out_abs.parents:
        if (above / STUDY_FILE).is_file() and not in_study:
            raise config_lib.ConfigError(
                f"{out} lies inside the study {above} (its {STUDY_FILE}): a study's evolution is written only by "
                f"`mjx-fable reproduce --out {above}`, whose later stages use it; choose a folder outside it")
    if is_arm_folder(out_abs):
        raise config_lib.ConfigError(
            f"{out} is the arm {out_abs.name} of the sweep {out_abs.parent}: its files are written with the sweep's; "
            f"continue the sweep with `mjx-fable evolve --out {out_abs.parent} --resume`, or choose another folder")
    if resume and not saved_file.is_file():
        raise FileNotFoundError(f"--resume: {saved_file} not found; nothing to resume in {out}")


def open_run(arms: list[Arm], out: Path, resume: bool, extend: bool, write_config: Callable[[], None],
             problems: dict, states: dict, identity: str, seeds: list[int]) -> tuple[dict, int, dict]:
    """Before the first generation: a fresh run writes its configs and empty logs; a resume checks that
    the checkpoint is this run's and that the logs cover it (before anything is written), loads it,
    drops the log lines written after it, restores a deleted best_genome.json and, when evolve.generations
    was raised (`extend`), rewrites the configs. `states` are the fresh states (the checkpoint's template).
    Returns (states, generations done, {arm: per run, the generation that scored its best so far, -1: none}).
    """
    start = 0
    scored = {a.name: np.full(a.cfg.evolve.n_runs, -1) for a in arms}
    if not resume:
        for a in arms:
            files.atomic_write(a.folder / "config.yaml", config_lib.dump(a.cfg))
            for log in ("generations.jsonl", INDIVIDUALS_FILE):  # a fresh run owns its logs
                files.atomic_write(a.folder / log, "", kind=f"{files.kind_of(log)}-new")
        write_config()
    else:
        # Everything is checked before anything is written: the checkpoint is this run's, the logs cover it.
        saved = out / (SWEEP_FILE if arms[0].name else "config.yaml")
        states, start, identified = load_checkpoint(out, states, identity=identity, seeds=seeds, saved=saved)
        for a in arms:
            if identified and start and not (a.folder / INDIVIDUALS_FILE).exists():
                raise files.FileError(f"log {a.folder / INDIVIDUALS_FILE}: missing, but the checkpoint covers {start} "
                                      "generation(s); restore it (it is never recreated partial), or start a fresh run")
        for a in arms:  # drop log lines written after the checkpoint (a kill between log and checkpoint)
            trim_log(a.folder / "generations.jsonl", start)
            if (a.folder / INDIVIDUALS_FILE).exists():  # (runs begun before it existed log from their resume on)
                trim_log(a.folder / INDIVIDUALS_FILE, start, complete=identified)
            scored[a.name] = scored_generations(a.folder, states[a.name], start)
            if start and not (a.folder / "best_genome.json").is_file():  # deleted: restored from the checkpoint
                files.write_json(a.folder / "best_genome.json",
                                 best_genome_doc(problems[a.name], states[a.name], start, scored[a.name]))
        if extend:  # evolve.generations raised on resume: the run's configs record the new count
            for a in arms:
                files.atomic_write(a.folder / "config.yaml", config_lib.dump(a.cfg))
            write_config()
    return states, start, scored


def log_row(g: int, cfg: config_lib.ExperimentConfig, state: tuple, log: tuple, wall: float) -> dict:
    row = {
        "generation": g,
        "best_distance": float(np.max(log.distance)),
        "mean_distance": float(np.mean(log.distance)),
        "best_so_far": float(np.max(np.asarray(state.best_distance))),
        "best_rmse": json_number(np.asarray(log.rmse).reshape(-1)[np.argmax(log.distance)]),
        "best_rmse_window": json_number(np.asarray(log.rmse_window).reshape(-1)[np.argmax(log.distance)]),
        "n_rfs_max": int(np.max(log.n_rfs_max)),  # receptive fields of the fullest leg (0 under pid)
        "overflow": int(np.sum(log.overflow)),  # LWPR updates that wanted a new field while all K slots were full
        "std": float(np.mean(log.std)),
        "invalid": int(np.sum(log.invalid)),
        "not_told": int(np.sum(~np.asarray(log.told))),  # runs whose generation had no valid rollout
        "fallen": int(np.sum(log.fallen)),
        "wall_s": round(wall, 3),
    }
    if cfg.evolve.n_runs > 1:
        row["best_distance_per_run"] = np.max(log.distance, axis=1).round(5).tolist()
    return row


INDIVIDUALS_FILE = "individuals.jsonl"
INDIVIDUALS_KEYS = ("generation", "x", "distance", "rmse", "rmse_window", "invalid", "fallen")


def individuals_row(g: int, log: tuple) -> dict:
    """Every individual a generation scored: its physical genome exactly as scored (float32 values, which
    JSON's shortest float64 repr gives back bit for bit) and its results, arrays shaped (S, P[, n])."""
    return {
        "generation": g,
        "x": np.asarray(log.x, np.float64).tolist(),
        "distance": [[json_number(v) for v in r] for r in np.asarray(log.distance)],
        "rmse": [[json_number(v) for v in r] for r in np.asarray(log.rmse)],
        "rmse_window": [[json_number(v) for v in r] for r in np.asarray(log.rmse_window)],
        "invalid": np.asarray(log.invalid).tolist(),
        "fallen": np.asarray(log.fallen).tolist(),
    }


def genome_file(source: Path) -> Path:
    """The best_genome.json a command reads from a run folder or a file; a sweep folder or a reproduce
    folder names the arm folders that hold one."""
    path = source / "best_genome.json" if source.is_dir() else source
    if path.is_file():
        return path
    hint = ""
    for folder in (source, source / "evolution"):
        if source.is_dir() and (folder / "sweep.yaml").is_file():
            arms = sorted(p.name for p in folder.iterdir() if (p / "best_genome.json").is_file())
            hint = f" ({source} is a {'reproduce' if folder != source else 'sweep'} folder; its arms: " + \
                ", ".join(str(folder / a) for a in arms) + ")"
            break
    raise config_lib.ConfigError(f"genome file not found: {path}{hint}")


def load_individuals(folder: str | Path) -> dict[str, np.ndarray]:
    """An arm's individuals.jsonl as arrays with leading (generation, run, individual): x (G, S, P, n)
    float32 and distance, rmse, rmse_window (float64, NaN for null), invalid, fallen (bool), generation (G,)."""
    path = Path(folder) / INDIVIDUALS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no individuals log (runs made before it existed keep only best_genome.json)")
    rows = files.read_jsonl(path, "individuals log", keys=INDIVIDUALS_KEYS)
    if not rows:
        raise files.FileError(f"individuals log {path}: holds no generation")
    shapes = {np.shape(row["x"])[:2] for row in rows}
    if len(shapes) != 1 or any(np.ndim(row["x"]) != 3 for row in rows):
        raise files.FileError(f"individuals log {path}: rows of different shapes {sorted(shapes)} (written by another config?)")

    def col(name, dtype):
        return np.asarray([[[np.nan if v is None else v for v in r] for r in row[name]] if dtype is np.float64
                           else row[name] for row in rows], dtype)

    return {
        "generation": np.asarray([row["generation"] for row in rows]),
        "x": np.asarray([row["x"] for row in rows], np.float32),
        "distance": col("distance", np.float64),
        "rmse": col("rmse", np.float64),
        "rmse_window": col("rmse_window", np.float64),
        "invalid": col("invalid", bool),
        "fallen": col("fallen", bool),
    }


def top_individuals(folder: str | Path, run: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The k best valid individuals run `run` of an arm ever scored, best first, identical genomes once:
    (x (k', n) float32, distance (k',), generation (k',)), k' <= k."""
    ind = load_individuals(folder)
    n_runs = ind["x"].shape[1]
    if not 0 <= run < n_runs:
        raise config_lib.ConfigError(f"{folder}: run {run} not in [0, {n_runs})")
    x = ind["x"][:, run].reshape(-1, ind["x"].shape[-1])
    d = np.where(ind["invalid"][:, run], -np.inf, np.nan_to_num(ind["distance"][:, run], nan=-np.inf)).reshape(-1)
    gen = np.repeat(ind["generation"], ind["x"].shape[2])
    picked, seen = [], set()
    for i in np.argsort(-d, kind="stable"):
        if not np.isfinite(d[i]) or len(picked) == k:
            break
        if x[i].tobytes() not in seen:
            seen.add(x[i].tobytes())
            picked.append(i)
    return x[picked], d[picked], gen[picked]


def scored_generations(folder: Path, state: tuple, start: int) -> np.ndarray:
    """On resume: per run, the generation (< start) that scored the checkpoint's best, found in the
    individuals log (the same genome, as scored, and the same score); -1 where the log lacks it (a run
    begun before the log existed)."""
    n_runs = np.shape(state.best_fitness)[0]
    out = np.full(n_runs, -1)
    if not start or not (folder / INDIVIDUALS_FILE).is_file():
        return out
    ind = load_individuals(folder)
    best_x, best_d = np.asarray(state.best_x, np.float32), np.asarray(state.best_distance, np.float64)
    for r in range(min(n_runs, ind["x"].shape[1])):
        hit = np.all(ind["x"][:, r] == best_x[r], axis=-1) & (ind["distance"][:, r] == best_d[r])  # (G, P)
        rows = np.nonzero(np.any(hit, axis=1))[0]
        if rows.size:
            out[r] = int(ind["generation"][rows[0]])
    return out


def trim_log(path: Path, start: int, complete: bool = True) -> None:
    """On resume: keep the log's lines of the generations the checkpoint covers (0 .. start-1), drop any
    later ones and a line cut off by a kill in mid-write, atomically. A log that lacks a covered
    generation (`complete`: every one must be there), or holds a damaged line before the end, is an error
    (nothing is rewritten)."""
    if not path.exists():
        raise files.FileError(f"log {path}: missing, but the checkpoint covers {start} generation(s)")
    rows = files.read_jsonl(path, "log", keys=("generation",), cut_last_ok=True)
    kept = [r for r in rows if r["generation"] < start]
    gens = [r["generation"] for r in kept]
    if (gens != list(range(start))) if complete else (gens != sorted(set(gens))):
        raise files.FileError(
            f"log {path}: holds generations {[r['generation'] for r in kept]}, but the checkpoint covers 0..{start - 1}; "
            "the log was edited or damaged (restore it, or start a fresh run)")
    if len(kept) != len(rows) or path.read_bytes()[-1:] not in (b"\n", b""):
        files.write_lines(path, kept)


# ---------------------------------------------------------------------------------------------
# The summary of a finished evolution (read back from its logs, so a resumed run's covers every generation)


FITNESS_FIGURE = "fitness"  # fitness.png + fitness.csv in each run or arm folder


def fitness_history(folder: str | Path) -> dict[str, np.ndarray]:
    """Per logged generation of a run (or arm) folder: "generation" (G,) and each run's "best" and "mean"
    score over its population (S, G; the score is the fitness, a distance; an invalid individual counts 0
    as in the log). From individuals.jsonl where it covers every generation of generations.jsonl, else from
    generations.jsonl (the best per run; the mean there is over all runs, so per run only for one run)."""
    folder = Path(folder)
    rows = files.read_jsonl(folder / "generations.jsonl", "log", keys=("generation", "best_distance", "mean_distance"))
    gens = np.asarray([r["generation"] for r in rows], int)
    num = lambda v: np.nan if v is None else float(v)  # noqa: E731
    if (folder / INDIVIDUALS_FILE).is_file():
        ind = load_individuals(folder)
        if ind["generation"].tolist() == gens.tolist():
            with np.errstate(invalid="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN run: NaN, a gap
                return {"generation": gens, "best": np.nanmax(ind["distance"], axis=2).T,
                        "mean": np.nanmean(ind["distance"], axis=2).T}
    if rows and "best_distance_per_run" in rows[0]:
        best = np.asarray([[num(v) for v in r["best_distance_per_run"]] for r in rows], np.float64).T
        return {"generation": gens, "best": best, "mean": np.full_like(best, np.nan)}
    return {"generation": gens, "best": np.asarray([[num(r["best_distance"]) for r in rows]]),
            "mean": np.asarray([[num(r["mean_distance"]) for r in rows]])}


def write_fitness_figure(folder: str | Path, title: str) -> dict[str, np.ndarray]:
    """fitness.png + fitness.csv in `folder` (plots.evolution_fitness of fitness_history); returns the history."""
    history = fitness_history(folder)
    if history["generation"].size:
        plots.evolution_fitness(history["generation"], history["best"], history["mean"], Path(folder) / FITNESS_FIGURE,
                                title=title)
    return history


SWEEP_FILE = "sweep.yaml"
