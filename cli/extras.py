"""Commands that need the `[train]` extra say so at once, instead of failing on an import."""

from __future__ import annotations

import importlib.util

import typer
from rich.console import Console

console = Console()


def require_train_extra(command: str, *modules: str) -> None:
    """Exit with a message naming what is missing when one of `modules` is not installed."""
    missing = [name for name in modules if importlib.util.find_spec(name) is None]
    if missing:
        console.print(
            f"[red]error:[/red] {command} needs {', '.join(missing)}, from the \\[train] extra: "
            "install it with scripts/bootstrap test,train (or pip install -e '.\\[train]')"
        )
        raise typer.Exit(2)
