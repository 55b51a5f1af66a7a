"""`rover-vision train-detector`: train YOLO11n on a YOLO dataset and export it to ONNX."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from cli.evaluate import SCORE_NAMES, score_cell
from cli.extras import require_train_extra

console = Console()


def train_detector(
    data: Annotated[
        Path, typer.Option(help="A YOLO data.yaml (synthetic export, converted Chang'e, or both).")
    ],
    out: Annotated[Path, typer.Option(help="Folder for the run, its weights and the ONNX export.")],
    epochs: Annotated[int, typer.Option(help="Most epochs (early stopping may end sooner).")] = 100,
    hours: Annotated[float | None, typer.Option(help="Stop after this much training time.")] = None,
    imgsz: Annotated[int, typer.Option(help="Input size.")] = 480,
    batch: Annotated[int, typer.Option(help="Batch size.")] = 16,
    patience: Annotated[int, typer.Option(help="Epochs without improvement before stopping.")] = 15,
    resume: Annotated[Path | None, typer.Option(help="A last.pt to go on from.")] = None,
    init_weights: Annotated[
        Path | None,
        typer.Option(help="A .pt of our own to start from (e.g. synthetic pre-training)."),
    ] = None,
    lr0: Annotated[
        float, typer.Option(help="Starting learning rate (less when going on from our own).")
    ] = 0.001,
    warmup_epochs: Annotated[
        float, typer.Option(help="Epochs of learning-rate warm-up (less when going on).")
    ] = 3.0,
    warmup_bias_lr: Annotated[
        float, typer.Option(help="Bias learning rate the warm-up starts from.")
    ] = 0.1,
    close_mosaic: Annotated[
        int, typer.Option(help="Last epochs without mosaic (counted from the expected epochs).")
    ] = 10,
    degrees: Annotated[
        float,
        typer.Option(
            help="Rotate training images by up to this much (boxes grow: flat ones most)."
        ),
    ] = 0.0,
    scale: Annotated[
        float,
        typer.Option(
            help="Zoom training images by a factor within 1 +- this (small things vanish)."
        ),
    ] = 0.6,
    eval_synth: Annotated[
        Path | None, typer.Option(help="Score the export on this synth drop's held-out sites.")
    ] = None,
    device: Annotated[str, typer.Option(help='"cpu", or a GPU index such as "0".')] = "cpu",
    eval_coco: Annotated[
        Path | None, typer.Option(help="Score the export on this COCO split folder.")
    ] = None,
) -> None:
    """Train the detector (no downloaded weights), offline, on every core, then score it."""
    from cli.nightly import prefect_defaults
    from training.eval_detector import coco_images, synth_images
    from training.train_detector import DetectorTrainConfig

    require_train_extra("train-detector", "ultralytics", "torch", "onnx")
    if not data.is_file():
        console.print(f"[red]error:[/red] {data}: no such data.yaml")
        raise typer.Exit(2)
    try:  # before hours of training, not after
        if eval_synth:
            synth_images(eval_synth)
        if eval_coco:
            coco_images(eval_coco)
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    conf = DetectorTrainConfig(
        epochs=epochs,
        hours=hours,
        imgsz=imgsz,
        batch=batch,
        patience=patience,
        resume_from=str(resume) if resume else None,
        init_weights=str(init_weights) if init_weights else None,
        lr0=lr0,
        warmup_epochs=warmup_epochs,
        warmup_bias_lr=warmup_bias_lr,
        close_mosaic=close_mosaic,
        degrees=degrees,
        scale=scale,
        device=device,
    )
    prefect_defaults()
    from flows.train_detector import train_detector as flow

    with console.status(f"training YOLO11n on {data} (follow {out}/worker.log)"):
        try:
            result = flow(
                data=str(data),
                out=str(out),
                conf=asdict(conf),
                eval_synth=str(eval_synth) if eval_synth else None,
                eval_coco=str(eval_coco) if eval_coco else None,
            )
        except RuntimeError as err:
            console.print(f"[red]error:[/red] {err}")
            raise typer.Exit(1) from None
    console.print(f"weights: {result['weights']}\nonnx:    {result['onnx']}")
    for name, value in sorted(result["metrics"].items()):
        console.print(f"  {name}: {value:.4f}")
    for name, scores in result["scores"].items():
        figures = ", ".join(f"{label} {score_cell(scores[k])}" for k, label in SCORE_NAMES.items())
        console.print(f"{name}: {figures}")


def convert_coco(
    coco: Annotated[
        Path, typer.Option(help="A COCO export with train/, valid/ and test/ folders.")
    ],
    out: Annotated[Path, typer.Option(help="Where to write the grey YOLO dataset.")],
) -> None:
    """Convert labelled lunar images (COCO) into a grey YOLO dataset with the detector's classes."""
    from training.detector_dataset import DROPPED, convert_coco

    try:
        report = convert_coco(coco, out)
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    for split, count in report.images.items():
        boxes = ", ".join(f"{n} {c}" for c, n in report.boxes.get(split, {}).items())
        console.print(f"{split}: {count} images; {boxes}")
    console.print(f"dropped: {report.dropped} ({', '.join(DROPPED)} are areas, not objects)")
    console.print(f"data: {out / 'data.yaml'}")


def quantize_detector(
    model: Annotated[Path, typer.Option(help="The float detector ONNX model.")],
    images: Annotated[
        list[Path],
        typer.Option(
            help="A folder of training images (CLAHE-enhanced) to calibrate on; repeatable."
        ),
    ],
    out: Annotated[Path, typer.Option(help="Where to write the int8 model.")],
    count: Annotated[int, typer.Option(help="Calibration images drawn from the folders.")] = 96,
    seed: Annotated[int, typer.Option(help="Seed of the draw.")] = 0,
) -> None:
    """Build a detector's int8 flight build (onnxruntime static quantization)."""
    require_train_extra("quantize-detector", "onnx")
    from training.quantize_detector import quantize_detector as quantize

    try:
        report = quantize(model, images, out, count=count, seed=seed)
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    console.print(
        f"{out}: {report.size_bytes / 1e6:.1f} MB, sha256 {report.out_sha256[:12]}, from "
        f"{report.source_sha256[:12]}, calibrated on {report.calibration_images} images, "
        f"{report.float_nodes} head nodes kept float"
    )
