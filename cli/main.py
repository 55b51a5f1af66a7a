"""Entry point of the `rover-vision` console script."""

from __future__ import annotations

import signal
import sys
from types import FrameType

import typer

from cli import camera, distances, evaluate, nightly, perceive, store, synth, train

app = typer.Typer(
    help="rover-vision: stereo vision for planetary rovers (NavCam archive drops to objects and their distances).",
    no_args_is_help=True,
)
app.add_typer(camera.app, name="camera")
app.add_typer(store.app, name="store")
app.command("synth")(synth.synth)
app.command("nightly")(nightly.nightly)
app.command("demo")(nightly.demo)
app.command("train-detector")(train.train_detector)
app.command("convert-coco")(train.convert_coco)
app.command("quantize-detector")(train.quantize_detector)
app.command("eval-detector")(evaluate.eval_detector)
app.command("perceive")(perceive.perceive)
app.command("build-training-set")(distances.build_training_set)
app.command("train-ann")(distances.train_ann)
app.command("eval-distances")(distances.eval_distances)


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
    running (the default handlers end the process before any clean-up)."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, _exit_on_signal)
    try:
        app()
    finally:
        if _stopped_by:
            sys.stderr.write(f"rover-vision: stopped by {_stopped_by[0].name}\n")


if __name__ == "__main__":
    main()
