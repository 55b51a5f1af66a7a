"""What several commands share: the console, error exits, Prefect's settings, the `[train]`
extra check, progress bars and score cells. Cheap to import: `--help` loads it."""

from __future__ import annotations

import importlib.util
import math
import os
import tempfile
from pathlib import Path
from typing import NoReturn

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

console = Console()

# the four scores of every detector evaluation, by key, with the names they are printed under
SCORE_NAMES = {
    "map50": "mAP50",
    "map50_95": "mAP50-95",
    "precision": "precision",
    "recall": "recall",
}


def fail(message: str, code: int = 2) -> NoReturn:
    """End the command with `message` (2: bad input; 1: the run itself failed)."""
    console.print(f"[red]error:[/red] {message}")
    raise typer.Exit(code) from None


def prefect_defaults() -> None:
    """Quiet, offline, local Prefect unless the user configured one."""
    home = Path(tempfile.gettempdir()) / "rover-vision-prefect"
    os.environ.setdefault("PREFECT_HOME", str(home))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
    os.environ.setdefault(
        "PREFECT_LOCAL_STORAGE_PATH", str(Path(os.environ["PREFECT_HOME"]) / "results")
    )


def require_train_extra(command: str, *modules: str) -> None:
    """Say at once which of `modules` (the `[train]` extra) is missing, not on an import."""
    missing = [name for name in modules if importlib.util.find_spec(name) is None]
    if missing:
        console.print(
            f"[red]error:[/red] {command} needs {', '.join(missing)}, from the \\[train] extra: "
            "install it with scripts/bootstrap test,train (or pip install -e '.\\[train]')"
        )
        raise typer.Exit(2)


def progress_bars() -> Progress:
    """Bars that name what they count, how far they are and how long it has taken."""
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    return Progress(*columns, console=console, transient=True)


def score_cell(value: float | None) -> str:
    """A score to three places; "-" where there is none (NaN, or null from a JSON)."""
    return "-" if value is None or math.isnan(value) else f"{value:.3f}"
