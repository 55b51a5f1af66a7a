"""Entry point of the `rover-vision` console script."""

from __future__ import annotations

import typer

from cli import camera, distances, evaluate, nightly, perceive, store, synth, train

app = typer.Typer(
    help="rover-vision: stereo vision for planetary rovers (NavCam archive drops to objects, distances and point clouds).",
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


if __name__ == "__main__":
    app()
