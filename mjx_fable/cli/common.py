"""What the commands share: the consoles, the progress display, the closing "wrote" lines and the
formats of numbers and comma-separated options."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from mjx_fable import cluster
from mjx_fable import config as config_lib

def console(stderr: bool = True):
    """A rich Console on stderr (messages, progress) or stdout (tables). Outside a terminal (piped, in a
    file) it neither wraps nor truncates: tables at their full width, one line per message and progress
    event (rich would cut both at 80 columns there)."""
    quiet = not cluster.current().writer  # a cluster's other processes print only their errors
    console = Console(stderr=stderr, quiet=quiet)
    return console if console.is_terminal else Console(stderr=stderr, width=100_000, soft_wrap=True, quiet=quiet)


def progress_bar(console):
    """A progress display for work whose size may be unknown at first: spinner, description, bar, done/total
    and elapsed time (in a terminal; elsewhere its last state is printed once, when it ends)."""
    return Progress(SpinnerColumn(), TextColumn("[progress.description]{task.description}"), BarColumn(),
                    MofNCompleteColumn(), TimeElapsedColumn(), console=console)


def wrote(console, *paths) -> None:
    """The closing "wrote PATH" lines of a command, one per file or folder that exists."""
    for path in paths:
        path = Path(path)
        if path.exists():
            console.print(f"wrote {path}{'/' if path.is_dir() else ''}", highlight=False)


def describe(cfg: config_lib.ExperimentConfig) -> str:
    e = cfg.evolve
    return (
        f"{e.population} individuals x {cfg.variants.n_robots * len(cfg.variants.friction)} variants"
        f"{f' x {e.fitness_draws} noise draws' if e.fitness_draws > 1 else ''}"
        f" x {cfg.rollout.duration:g} s ({e.n_runs} run{'s' if e.n_runs > 1 else ''}, {e.strategy})"
    )


def finite(x):
    return float(x) if np.isfinite(x) else None


def fmt(value, spec: str) -> str:
    """A logged number for the terminal; the log's null (NaN/inf, strict JSON) prints as nan."""
    return "nan" if value is None else format(value, spec)


def parse_floats(text: str, name: str) -> list[float]:
    items = text.split(",")
    empty = [i for i, x in enumerate(items) if not x.strip()]
    if empty:
        raise config_lib.ConfigError(f"--{name}: item {empty[0] + 1} of {text!r} is empty")
    try:
        return [float(x) for x in items]
    except ValueError:
        raise config_lib.ConfigError(f"--{name}: expected comma-separated numbers, got {text!r}") from None
