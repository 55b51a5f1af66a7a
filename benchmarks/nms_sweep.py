"""mAP50 on the validation sets at each class-wise NMS overlap, for one or more detectors: how
`rovervision.detect.NMS_IOU` is chosen (the largest sum of the two sets' mAP50).

    python benchmarks/nms_sweep.py --model A.onnx [--model B.onnx] --synth DROP ... \
        --coco VALID_SPLIT [--iou 0.45 --iou 0.5 ...]

The synthetic drops are scored on their val sites; never give a test split here.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from rich.table import Table

from roverpipeline.training.eval_detector import coco_images, evaluate_model, synth_images

OVERLAPS = (0.45, 0.5, 0.55, 0.6, 0.65, 0.7)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, action="append", required=True)
    parser.add_argument("--synth", type=Path, action="append", required=True)
    parser.add_argument("--coco", type=Path, required=True, help="a COCO validation split")
    parser.add_argument("--iou", type=float, action="append", help="overlaps to try")
    args = parser.parse_args()
    sets = {
        "synthetic val": [i for drop in args.synth for i in synth_images(drop, "val")],
        args.coco.name: coco_images(args.coco),
    }
    table = Table(
        title="mAP50 by NMS overlap ("
        + ", ".join(f"{n} {len(i)} images" for n, i in sets.items())
        + ")"
    )
    for column in ("model", "NMS IoU", *sets, "sum"):
        table.add_column(column, justify="left" if column == "model" else "right")
    for model in args.model:
        for iou in args.iou or OVERLAPS:
            scores = [
                evaluate_model(model, images, iou_threshold=iou)["map50"]
                for images in sets.values()
            ]
            table.add_row(
                model.name, f"{iou:.2f}", *(f"{s:.3f}" for s in scores), f"{sum(scores):.3f}"
            )
    Console(width=120).print(table)


if __name__ == "__main__":
    main()
