"""The files of a study folder that more than one part of the study reads: the stage record
(stages.json: which stages ran, when, where, on which physics), the stage tables (table.csv) and the
saved traces (traces.npz), and the statistics' JSON.

Written by `reproduce`'s stages, read by the stages after them and by `report` (which therefore needs
nothing of reproduce itself). Every reader names the file and the problem when a file is missing or
damaged (files.FileError).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from mjx_fable import experiments, files

# The stages of `mjx-fable reproduce`, in order (mjx_fable.study.reproduce runs them).
# The stages in the order they run: the study's tests (experiments.STUDY_TESTS) after the selection.
STAGES = ("evolve", "select", "budget", *experiments.STUDY_TESTS, "stats", "figures", "videos", "report")
STUDY_FILE = "study.yaml"
STAGES_FILE = "stages.json"
TABLE_COLUMNS = ("controller", "arm", "run", "robot", "ground", "distance", "rmse")


def stage_wall(stage: dict) -> float:
    """A stage's wall time over every process that ran it: the one that finished it, plus, for an evolution
    resumed from a checkpoint, its generations before the resume (their logged walls; what a killed process
    spent compiling and on its unfinished generation is lost)."""
    resumed = (stage.get("summary") or {}).get("resume") or {}
    return float(stage["wall_s"]) + float(resumed.get("wall_s_before", 0.0))


def _missing(path: Path) -> FileNotFoundError:
    return FileNotFoundError(f"{path}: missing (its stage has not run; rerun with --redo)")


def write_table(path: Path, table: dict[str, np.ndarray]) -> None:
    """A long table as CSV (pandas), written atomically (plain CSV: its format version is stages.json's)."""
    files.atomic_write(path, pd.DataFrame(table).to_csv(index=False))


def read_table(path: Path, columns=TABLE_COLUMNS, rows: int | None = None):
    """A stage's table.csv as a DataFrame; a damaged or foreign file is a FileError naming it: one cut off
    (not ending in a newline, as every table written ends), a row with an empty or non-finite value in
    TABLE_COLUMNS (a distance is a number even for an invalid rollout: 0), or, with `rows`, another
    number of rows than the test that wrote it has (a file cut at a line's end)."""
    if not path.is_file():
        raise _missing(path)
    text = files.read_text(path, "table")  # empty / binary / not UTF-8
    if not text.endswith("\n"):
        raise files.FileError(f"table {path}: cut off (its last line is incomplete); rerun its stage (--redo)")
    try:
        df = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as e:
        raise files.FileError(f"table {path}: not a readable CSV ({str(e).splitlines()[0]})") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise files.FileError(f"table {path}: lacks the column(s) {', '.join(missing)} (not a stage table, or cut off)")
    for col in (c for c in TABLE_COLUMNS if c in df.columns):
        bad = df[col].isna()
        if df[col].dtype.kind in "fi":
            bad |= ~np.isfinite(df[col].to_numpy(np.float64))
        if bad.any():
            i = int(np.argmax(bad.to_numpy()))
            raise files.FileError(f"table {path}: row {i + 1} has {col} = {df[col].iloc[i]} (empty or not finite: "
                                  "the file was edited or damaged; rerun its stage with --redo)")
    if rows is not None and len(df) != rows:
        raise files.FileError(f"table {path}: holds {len(df)} rows, but its test has {rows} rollouts (cut off or "
                              "edited; rerun its stage with --redo)")
    return df


def save_traces(path: Path, traces: dict[str, dict[str, np.ndarray]]) -> None:
    """Named single-rollout traces -> one npz (keys "i.field") + the names in "names"."""
    names = list(traces)
    arrays = {f"{i}.{k}": v for i, name in enumerate(names) for k, v in traces[name].items()}
    files.save_npz(path, {"names": np.asarray(names), **arrays})


def load_traces(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """`save_traces`'s file back: {name: {field: array}}."""
    if not path.is_file():
        raise _missing(path)
    z, _ = files.load_npz(path, "traces")
    if "names" not in z:
        raise files.FileError(f"traces {path}: no names entry (not written by mjx-fable reproduce)")
    names = [str(n) for n in z["names"]]
    out = {name: {} for name in names}
    for key, value in z.items():
        if key == "names":
            continue
        i, _, field = key.partition(".")
        if not i.isdigit() or int(i) >= len(names) or not field:
            raise files.FileError(f"traces {path}: unexpected entry {key!r}")
        out[names[int(i)]][field] = value
    return out


def read_anova(out: Path, run: int) -> dict:
    """The stats stage's ANOVA of run `run` (stats/anova_run<run>.json)."""
    return files.read_json(out / "stats" / f"anova_run{run}.json", "statistics", keys=("anova", "simple_effects"))


def load_stages(out: Path) -> dict:
    """stages.json of study folder `out` ({} before the first stage), its format version removed."""
    path = out / STAGES_FILE
    if not path.exists():
        return {}
    try:
        doc = files.read_json(path, "stage record")
    except files.FileError as e:
        raise files.FileError(f"{e}; delete it to rerun every stage") from None
    doc.pop(files.VERSION_KEY, None)
    for name, rec in doc.items():
        if name not in (*STAGES, "machine") or not isinstance(rec, dict):
            raise files.FileError(f"stage record {path}: unexpected entry {name!r} (not written by mjx-fable reproduce)")
    return doc
