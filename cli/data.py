"""`rover-vision synth`, `convert-coco` and `build-training-set`: the data the models learn from.

The synth options' defaults and rig kinds are written out, not read from `SynthOptions` and
synth.rigs: those modules import Open3D, numpy and OpenCV, which `--help` should not wait for.
tests/test_cli.py holds them equal.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from cli.checks import check_drop, check_input_folder, check_output_folder, check_store
from cli.common import console, fail, prefect_defaults, progress_bars, run_failed
from synth.rigs import RIG_KINDS


def synth(
    out: Annotated[
        Path,
        typer.Option("--out", help="Folder to write DIR/nav (the drop), DIR/truth and DIR/yolo."),
    ],
    sites: Annotated[int, typer.Option(help="Landing sites (one terrain each).", min=1)] = 2,
    frames: Annotated[
        int, typer.Option(help="Stereo pairs per site, along the rover's path.", min=1)
    ] = 4,
    seed: Annotated[int, typer.Option(help="Same seed and options, same bytes.")] = 0,
    size: Annotated[tuple[int, int], typer.Option(help="Image width and height.")] = (1024, 1024),
    rig: Annotated[str, typer.Option(help=f"Camera rig: {', '.join(RIG_KINDS)}.")] = "isro",
    preview: Annotated[
        bool, typer.Option(help="Also write DIR/preview.png, the left images with truth boxes.")
    ] = False,
    supersample: Annotated[
        bool, typer.Option(help="Four rays a pixel for the picture (slower).")
    ] = False,
) -> None:
    """Render a synthetic NavCam archive drop, laid out as ISRO's, with exact truth beside it."""
    if rig not in RIG_KINDS:
        fail(f"unknown rig {rig!r}; choose one of {', '.join(RIG_KINDS)}")
    check_output_folder(out, "--out")
    from synth.generate import SynthOptions, generate

    try:
        options = SynthOptions(
            sites=sites,
            frames=frames,
            seed=seed,
            size=tuple(size),
            rig=rig,
            preview=preview,
            supersample=supersample,
        )
    except ValueError as err:
        fail(str(err))
    with progress_bars() as progress:
        task = progress.add_task("rendering pairs", total=sites * frames)
        result = generate(
            out, options, progress=lambda done, total: progress.update(task, completed=done)
        )
    console.print(f"wrote {result.pairs} stereo pairs ({result.objects} object views) to {out}")
    console.print(f"  drop:  {result.drop}")
    console.print(f"  truth: {result.truth}")
    console.print(f"  yolo:  {out / 'yolo' / 'data.yaml'}")
    if preview:
        console.print(f"  preview: {out / 'preview.png'}")


def convert_coco(
    coco: Annotated[
        Path, typer.Option(help="A COCO export with train/, valid/ and test/ folders.")
    ],
    out: Annotated[Path, typer.Option(help="Where to write the grey YOLO dataset.")],
) -> None:
    """Convert labelled lunar images (COCO) into a grey YOLO dataset with the detector's classes."""
    check_output_folder(out, "--out")
    from training.detector_dataset import DROPPED, convert_coco

    try:
        report = convert_coco(coco, out)
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        fail(str(err))
    for split, count in report.images.items():
        boxes = ", ".join(f"{n} {c}" for c, n in report.boxes.get(split, {}).items())
        console.print(f"{split}: {count} images; {boxes}")
    console.print(f"dropped: {report.dropped} ({', '.join(DROPPED)} are areas, not objects)")
    console.print(f"data: {out / 'data.yaml'}")


def build_training_set(
    drop: Annotated[str, typer.Option(help="The drop: a folder or s3:// prefix of products.")],
    store: Annotated[str, typer.Option(help="The artifact store: a folder or s3://bucket/prefix.")],
    truth: Annotated[
        Path | None,
        typer.Option(help="A synthetic drop's truth folder: carry true points for evaluation."),
    ] = None,
) -> None:
    """Label whole-frame keypoints of a drop's pairs by CAHV triangulation, split by pair."""
    check_drop(drop, "--drop")
    check_store(store)
    if truth is not None:
        check_input_folder(truth, "--truth")
    prefect_defaults()
    from flows.training_set import training_set

    try:
        with console.status(f"labelling the keypoints of {drop}"):
            result = training_set(drop=drop, store=store, truth=str(truth) if truth else None)
    except Exception as err:  # noqa: BLE001 - whatever failed the run, say what and exit non-zero
        run_failed("training set", err)
    table = Table(title=f"training set {result['training_set']['key'][:16]}...")
    for column in ("split", "pairs", "keypoints"):
        table.add_column(column, justify="left" if column == "split" else "right")
    for name, counts in result["splits"].items():
        table.add_row(name, str(counts["pairs"]), str(counts["keypoints"]))
    console.print(table)
    console.print(f"store: {store}")
