"""What several commands share: the console, error exits, the `--debug` switch, Prefect's
settings, the `[train]` extra check, progress bars, score cells, and the output of a command
as tables or, with --json, as one JSON document. Cheap to import: `--help` loads it."""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import date, datetime
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console, JustifyMethod, RenderableType
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from typer.models import OptionInfo

# Piped to a file or a log, a table keeps its full ids and unwrapped columns: rich would
# otherwise lay it out for 80 columns
console = Console(width=None if sys.stdout.isatty() else 4096)

# options several commands take, written once
DropArgument = Annotated[
    str,
    typer.Argument(
        help="The drop: a folder or s3:// prefix (a PRADAN bundle, a flat folder, a PDS3 volume)."
    ),
]
StoreOption = Annotated[
    str, typer.Option("--store", help="The artifact store: a folder or s3://bucket/prefix.")
]
MonoOption = Annotated[
    str | None,
    typer.Option(
        help="The monocular source: mono (the shipped network) or depth-anything "
        "(needs --mono-weights)."
    ),
]
MonoWeightsOption = Annotated[
    Path | None,
    typer.Option(
        help="mono: another ONNX file of training/train_mono.py; depth-anything: the ONNX file "
        "python -m roverpipeline.training.export_depth_anything makes of a local weights folder (Hugging Face "
        "layout). Nothing is downloaded."
    ),
]

# the four scores of every detector evaluation, by key, with the names they are printed under
SCORE_NAMES = {
    "map50": "mAP50",
    "map50_95": "mAP50-95",
    "precision": "precision",
    "recall": "recall",
}


def fail(message: str, code: int = 2) -> NoReturn:
    """End the command with `message` on one line, however long (2: bad input; 1: the run
    itself failed). `message` is plain text: brackets in a path are not markup."""
    console.print(f"[red]error:[/red] {escape(message)}", soft_wrap=True)
    raise typer.Exit(code) from None


# set for each run by the top-level callback of cli.main from `rover-vision --debug`
_SWITCHES = {"debug": False}


def set_debugging(on: bool) -> None:
    _SWITCHES["debug"] = on


def debugging() -> bool:
    """Whether `rover-vision --debug` was given: then an unexpected exception goes on with its
    traceback instead of ending the command with one line (see cli.main)."""
    return _SWITCHES["debug"]


def run_failed(name: str, err: Exception) -> NoReturn:
    """End a command whose flow run raised `err`: `NAME failed: Type: message`, exit status 1;
    with --debug, `err` goes on with its traceback. Call it in an `except` block."""
    if debugging():
        raise err
    console.print(
        f"[red]{escape(name)} failed:[/red] {type(err).__name__}: {escape(str(err))}",
        soft_wrap=True,
    )
    raise typer.Exit(1) from None


def prefect_defaults() -> None:
    """Quiet, offline, local Prefect unless the user configured one; call it before the flows
    are imported. Without a configured API, the command's own process (cli.main.main; not
    typer's CliRunner) starts Prefect's temporary server now, so that it starts while the
    flows import, and so that it dies with the command even on SIGKILL (cli.prefect_server).
    Flow and task runs' own log records (a failed run's traceback, at ERROR) go to the API
    only, not to the console: the command says in one line what failed (run_failed); with
    --debug they are printed too."""
    from roverpipeline.cli import prefect_server

    home = Path(tempfile.gettempdir()) / "rover-vision-prefect"
    os.environ.setdefault("PREFECT_HOME", str(home))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90")
    os.environ.setdefault(
        "PREFECT_LOCAL_STORAGE_PATH", str(Path(os.environ["PREFECT_HOME"]) / "results")
    )
    # records of these loggers still go to their own handler (the API); Prefect's logging.yml
    # sets no `propagate` for them, so this holds through its logging set-up at import
    for name in ("prefect.flow_runs", "prefect.task_runs"):
        logging.getLogger(name).propagate = debugging()
    if prefect_server.owns_server():  # the command's own process (cli.main.main)
        prefect_server.ensure_server(Path(os.environ["PREFECT_HOME"]).expanduser(), debugging())
    prefect_server.tag_flow_runs()  # so that a later command can tell a killed command's runs


def require_extra(command: str, extra: str, *modules: str, bootstrap: str | None = None) -> None:
    """Say at once which of `modules` (the `[extra]` extra) is missing, not on an import;
    `bootstrap` is the argument of scripts/bootstrap that installs it (default: the extra)."""
    missing = [name for name in modules if importlib.util.find_spec(name) is None]
    if missing:
        console.print(
            f"[red]error:[/red] {command} needs {', '.join(missing)}, from the \\[{extra}] extra: "
            f"install it with scripts/bootstrap {bootstrap or extra} (or pip install -e '.\\[{extra}]')"
        )
        raise typer.Exit(2)


def require_train_extra(command: str, *modules: str) -> None:
    """require_extra for the training commands."""
    require_extra(command, "train", *modules, bootstrap="test,train")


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


# A command's output: tables and lines for a person, or with --json one JSON document on
# stdout for a script, holding the same rows and facts (ids in full, numbers as numbers)
JSON_HELP = (
    "Print one JSON document on stdout instead of the tables: ids in full, numbers as numbers, "
    "units in the key names; progress, warnings and errors go to stderr."
)
# the commands whose --json names a file: `-` prints the document as JSON_HELP says
JSON_FILE_HELP = (
    "Write {what} here (JSON), and print the table. `--json -` prints it on stdout instead of "
    "the table, as the --json flag of the other commands does (progress, warnings and errors "
    "go to stderr)."
)
STDOUT = Path("-")


def set_json_output(on: bool) -> None:
    """Send everything the console prints to stderr (on), so that stdout holds the JSON
    document alone, or back to stdout; cli.main sets it off around each run."""
    console.stderr = on


def _json_flag(value: bool) -> bool:
    """--json given: the console goes to stderr at parsing, before the argument checks."""
    if value:
        set_json_output(True)
    return value


def _json_file(value: Path | None) -> Path | None:
    """--json PATH given `-`: the document goes to stdout, the console to stderr."""
    if value == STDOUT:
        set_json_output(True)
    return value


JsonFlag = Annotated[bool, typer.Option("--json", help=JSON_HELP, callback=_json_flag)]


def json_file_option(what: str) -> OptionInfo:
    """The --json PATH option of a command that writes `what` as a JSON file; `-` prints it."""
    return typer.Option("--json", help=JSON_FILE_HELP.format(what=what), callback=_json_file)


def plain(value: Any) -> Any:
    """`value` as strict JSON holds it: NaN and infinities as null, times as ISO 8601 text,
    numpy numbers and arrays as Python's, tuples as lists and paths as text."""
    if isinstance(value, dict):
        return {str(key): plain(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [plain(item) for item in value]
    if type(value).__module__ == "numpy":
        return plain(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, datetime | date):
        return value.isoformat()
    if isinstance(value, Path):
        return str(value)
    return value


def print_json(document: Any) -> None:
    """`document` on stdout, the one thing printed there with --json."""
    typer.echo(json.dumps(plain(document), indent=2, allow_nan=False))


@dataclass(frozen=True)
class Column:
    """A table column: its header, and its cell's text made from one row (the JSON keeps the
    row's own values)."""

    header: str
    cell: Callable[[Any], str]
    justify: JustifyMethod = "left"
    min_width: int | None = None
    no_wrap: bool = False


def rows_table(
    title: str | None, columns: Sequence[Column], rows: Sequence[Any], show_header: bool = True
) -> Table:
    """A rich Table of `rows`, a cell a column."""
    table = Table(title=title, show_header=show_header)
    for column in columns:
        table.add_column(
            column.header,
            justify=column.justify,
            min_width=column.min_width,
            no_wrap=column.no_wrap,
        )
    for row in rows:
        table.add_row(*(column.cell(row) for column in columns))
    return table


class Output:
    """What a command prints: tables and lines for a person, or with --json one document of
    the same rows and facts, printed by `done`. Call `done` before an exit status other than
    0 too, so that a script reads the document either way."""

    def __init__(self, as_json: bool) -> None:
        self.as_json = as_json
        self.document: dict[str, Any] = {}

    def put(self, key: str, value: Any) -> None:
        """A fact for the JSON only: a person reads it in a table or line of its own."""
        self.document[key] = value

    def show(self, what: RenderableType) -> None:
        """A table or a line for a person only."""
        if not self.as_json:
            console.print(what, soft_wrap=isinstance(what, str))

    def fact(self, key: str, value: Any, line: str) -> None:
        """`value` under `key` in the JSON; for a person, `line` says it."""
        self.put(key, value)
        self.show(line)

    def table(
        self,
        key: str,
        rows: list[Any],
        columns: Sequence[Column],
        title: str | None = None,
        limit: int | None = None,
        show_header: bool = True,
    ) -> None:
        """Every row under `key` in the JSON; for a person, a table of the first `limit`."""
        self.put(key, rows)
        self.show(rows_table(title, columns, rows[:limit], show_header))

    def done(self) -> None:
        """Print the JSON document (with --json; the tables are printed already)."""
        if self.as_json:
            print_json(self.document)
