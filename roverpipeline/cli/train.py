"""`rover-vision train-detector`, `quantize-detector` and `train-ann`: build the shipped models."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer

from roverpipeline.cli.checks import check_output_file, check_output_folder, check_store
from roverpipeline.cli.common import (
    SCORE_NAMES,
    Column,
    JsonFlag,
    Output,
    console,
    fail,
    prefect_defaults,
    require_train_extra,
    score_cell,
)
from roverpipeline.training.train_detector import DetectorTrainConfig

_TRAIN = DetectorTrainConfig()


def train_detector(
    data: Annotated[
        Path, typer.Option(help="A YOLO data.yaml (synthetic export, converted Chang'e, or both).")
    ],
    out: Annotated[Path, typer.Option(help="Folder for the run, its weights and the ONNX export.")],
    epochs: Annotated[
        int, typer.Option(help="Most epochs (early stopping may end sooner).")
    ] = _TRAIN.epochs,
    hours: Annotated[
        float | None, typer.Option(help="Stop after this much training time.")
    ] = _TRAIN.hours,
    imgsz: Annotated[int, typer.Option(help="Input size.")] = _TRAIN.imgsz,
    batch: Annotated[int, typer.Option(help="Batch size.")] = _TRAIN.batch,
    patience: Annotated[
        int, typer.Option(help="Epochs without improvement before stopping.")
    ] = _TRAIN.patience,
    resume: Annotated[Path | None, typer.Option(help="A last.pt to go on from.")] = None,
    init_weights: Annotated[
        Path | None,
        typer.Option(help="A .pt of our own to start from (e.g. synthetic pre-training)."),
    ] = None,
    lr0: Annotated[
        float, typer.Option(help="Starting learning rate (less when going on from our own).")
    ] = _TRAIN.lr0,
    warmup_epochs: Annotated[
        float, typer.Option(help="Epochs of learning-rate warm-up (less when going on).")
    ] = _TRAIN.warmup_epochs,
    warmup_bias_lr: Annotated[
        float, typer.Option(help="Bias learning rate the warm-up starts from.")
    ] = _TRAIN.warmup_bias_lr,
    close_mosaic: Annotated[
        int, typer.Option(help="Last epochs without mosaic (counted from the expected epochs).")
    ] = _TRAIN.close_mosaic,
    degrees: Annotated[
        float,
        typer.Option(
            help="Rotate training images by up to this much (boxes grow: flat ones most)."
        ),
    ] = _TRAIN.degrees,
    scale: Annotated[
        float,
        typer.Option(
            help="Zoom training images by a factor within 1 +- this (small things vanish)."
        ),
    ] = _TRAIN.scale,
    eval_synth: Annotated[
        Path | None, typer.Option(help="Score the export on this synth drop's held-out sites.")
    ] = None,
    device: Annotated[str, typer.Option(help='"cpu", or a GPU index such as "0".')] = _TRAIN.device,
    eval_coco: Annotated[
        Path | None, typer.Option(help="Score the export on this COCO split folder.")
    ] = None,
) -> None:
    """Train the detector (no downloaded weights), offline, on every core, then score it."""
    from roverpipeline.training.eval_detector import coco_images, synth_images

    require_train_extra("train-detector", "ultralytics", "torch", "onnx")
    if not data.is_file():
        fail(f"{data}: no such data.yaml")
    check_output_folder(out, "--out")
    try:  # before hours of training, not after
        if eval_synth:
            synth_images(eval_synth)
        if eval_coco:
            coco_images(eval_coco)
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        fail(str(err))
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
    from roverpipeline.flows.train_detector import train_detector as flow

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
            fail(str(err), code=1)
    console.print(f"weights: {result['weights']}\nonnx:    {result['onnx']}")
    for name, value in sorted(result["metrics"].items()):
        console.print(f"  {name}: {value:.4f}")
    for name, scores in result["scores"].items():
        figures = ", ".join(f"{label} {score_cell(scores[k])}" for k, label in SCORE_NAMES.items())
        console.print(f"{name}: {figures}")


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
    check_output_file(out, "--out")
    from roverpipeline.training.quantize_detector import quantize_detector as quantize

    try:
        report = quantize(model, images, out, count=count, seed=seed)
    except (OSError, ValueError) as err:  # a missing or unwritable file, bad input
        fail(str(err))
    console.print(
        f"{out}: {report.size_bytes / 1e6:.1f} MB, sha256 {report.out_sha256[:12]}, from "
        f"{report.source_sha256[:12]}, calibrated on {report.calibration_images} images, "
        f"{report.float_nodes} head nodes kept float"
    )


NETWORK_COLUMNS = (
    Column("variant", lambda row: row["variant"]),
    Column("vs CAHV median", lambda row: f"{row['vs_cahv_median_cm']:.4f} cm", "right"),
    Column("IQR", lambda row: "{:.4f}-{:.4f} cm".format(*row["vs_cahv_iqr_cm"]), "right"),
    Column("vs truth median", lambda row: f"{row['vs_truth_median_cm']:.4f} cm", "right"),
    Column("sha256", lambda row: row["sha256"][:16], "right"),
    Column(
        "current",
        lambda row: "promoted" if row["promoted"] else "kept the current one",
        "right",
    ),
)


def train_ann(
    store: Annotated[str, typer.Option(help="The store holding the training set.")],
    out: Annotated[
        Path,
        typer.Option(
            help="Where to write the ONNX models and cards (models/ replaces the shipped ones)."
        ),
    ],
    training_set: Annotated[
        str | None, typer.Option(help="The training set's artifact key (default: the newest).")
    ] = None,
    variant: Annotated[
        list[str] | None, typer.Option(help="paper and/or physics (default: both).")
    ] = None,
    rig: Annotated[
        str | None,
        typer.Option("--rig", help="Only this rig's network (a rig id; default: every rig's)."),
    ] = None,
    as_json: JsonFlag = False,
) -> None:
    """Train the distance network (both variants), score it, write ONNX + card, register it."""
    require_train_extra("train-ann", "torch", "onnx")
    check_store(store, must_exist=True)
    check_output_folder(out, "--out")
    prefect_defaults()
    from roverpipeline.flows.train_ann import train_networks

    variants = tuple(variant or ("paper", "physics"))
    try:
        with console.status(f"training {', '.join(variants)} on {store}"):
            result = train_networks(
                store=store, training_set=training_set, out=str(out), variants=variants, rig_id=rig
            )
    except (LookupError, ValueError, TypeError) as err:
        fail(str(err))
    rows = [
        {
            "variant": name,
            "vs_cahv_median_cm": trained["scores"]["vs_cahv"]["median_cm"],
            "vs_cahv_iqr_cm": trained["scores"]["vs_cahv"]["iqr_cm"],
            "vs_truth_median_cm": trained["scores"]["vs_truth"]["median_cm"],
            "sha256": trained["sha256"],
            "promoted": trained["promoted"],
        }
        for name, trained in result.items()
    ]
    output = Output(as_json)
    output.table("networks", rows, NETWORK_COLUMNS, "distance networks, test split, 1-10 m")
    output.done()
