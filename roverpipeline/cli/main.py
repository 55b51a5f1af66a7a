"""Entry point of the `rover-vision` console script: the command groups, `--debug`, the one-line
report of an unexpected error, and stop signals.

Each command lives in its group's module (run, reconstruct, data, train, evaluate, store,
camera), which imports its heavy dependencies (Prefect, the flows, Open3D, torch) only when it
runs. Its arguments are checked first (cli.checks), so that a wrong one is told in a fraction of
a second.
"""

from __future__ import annotations

import signal
import sys
from types import FrameType
from typing import Annotated, Any

import typer
from rich.markup import escape
from typer.core import TyperGroup

from roverpipeline.cli import camera, data, evaluate, prefect_server, reconstruct, run, store, train
from roverpipeline.cli.common import console, debugging, set_debugging, set_json_output


class Commands(TyperGroup):
    """The top-level group. Whatever a command raises that typer does not handle itself (its
    exits, fail() included, usage errors and Ctrl-C are) is unexpected: a bug, or a failure
    no check foresaw. It ends the command with one line, `error: Type: message`, and exit
    status 1; with `rover-vision --debug` it goes on, with its traceback. Every command and
    sub-command runs inside this `main`, so this is the one place that decides."""

    def main(self, *args: Any, **kwargs: Any) -> Any:
        set_debugging(False)  # until the callback has read the options of this run
        set_json_output(False)  # until a --json of this run sends the console to stderr
        try:
            return self._main(*args, **kwargs)
        finally:
            set_json_output(False)  # for whatever prints after, in this process

    def _main(self, *args: Any, **kwargs: Any) -> Any:
        if not kwargs.get("standalone_mode", True):
            return super().main(*args, **kwargs)  # the caller handles every exception
        try:
            return super().main(*args, **kwargs)
        except Exception as err:
            if debugging():
                raise
            console.print(
                f"[red]error:[/red] {type(err).__name__}: {escape(str(err))} "
                "[dim](rover-vision --debug ... shows the traceback)[/dim]",
                soft_wrap=True,
            )
            sys.exit(1)


app = typer.Typer(
    cls=Commands,
    help="rover-vision: stereo vision for planetary rovers (NavCam archive drops to objects and their distances).",
    no_args_is_help=True,
)


@app.callback()
def options(
    debug: Annotated[
        bool,
        typer.Option(
            "--debug", help="Let an unexpected error go on with its traceback (one line without)."
        ),
    ] = False,
) -> None:
    """The options of every command, given before its name: rover-vision --debug nightly ..."""
    set_debugging(debug)


# a command's help panel names the module it is written in (store and camera are their own)
app.command("demo", rich_help_panel="run")(run.demo)
app.command("nightly", rich_help_panel="run")(run.nightly)
app.command("perceive", rich_help_panel="run")(run.perceive)
app.command("depth", rich_help_panel="run")(run.depth)
app.command("reconstruct", rich_help_panel="site")(reconstruct.reconstruct)
app.command("eval-site", rich_help_panel="site")(reconstruct.eval_site)
app.command("synth", rich_help_panel="data")(data.synth)
app.command("convert-coco", rich_help_panel="data")(data.convert_coco)
app.command("build-training-set", rich_help_panel="data")(data.build_training_set)
app.command("train-detector", rich_help_panel="train")(train.train_detector)
app.command("quantize-detector", rich_help_panel="train")(train.quantize_detector)
app.command("train-ann", rich_help_panel="train")(train.train_ann)
app.command("eval-detector", rich_help_panel="evaluate")(evaluate.eval_detector)
app.command("eval-distances", rich_help_panel="evaluate")(evaluate.eval_distances)
app.command("eval-depth", rich_help_panel="evaluate")(evaluate.eval_depth)
app.command("check-geometry", rich_help_panel="evaluate")(evaluate.check_geometry)
app.add_typer(store.app, name="store")
app.add_typer(camera.app, name="camera")


@app.command()
def version() -> None:
    """Print the version of rover-vision."""
    from rovervision import __version__

    typer.echo(__version__)


STOP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name)
)
_stopped_by: list[signal.Signals] = []


def _exit_on_signal(signum: int, frame: FrameType | None) -> None:
    """The first stop signal ends the command; later ones only wait for its clean-up."""
    if _stopped_by:
        return
    _stopped_by.append(signal.Signals(signum))
    raise SystemExit(128 + signum)


def main() -> None:
    """Run the CLI; SIGTERM and SIGHUP end it as an exception would, so that Prefect's temporary
    server and a training worker are stopped and the flow run is marked crashed, not left
    running (the default handlers end the process before any clean-up).

    A flow command starts the temporary server itself (cli.prefect_server): early, and so
    that it dies with the command even on SIGKILL. It is stopped from an atexit hook, not
    here: Prefect sends its last events and logs from hooks that run after this returns."""
    prefect_server.run_own_server()
    for signum in STOP_SIGNALS:
        signal.signal(signum, _exit_on_signal)
    try:
        app()
    finally:
        if _stopped_by:
            sys.stderr.write(f"rover-vision: stopped by {_stopped_by[0].name}\n")


if __name__ == "__main__":
    main()
