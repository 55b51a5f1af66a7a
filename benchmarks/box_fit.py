"""How a detector's boxes sit on the true ones, class by class: of the true boxes, the share
that a prediction of the same class overlaps (IoU 0.1 or more, at score 0.1 or more), the share
that one fits at IoU 0.5, and, over the overlapped ones, the median IoU and the median ratio of
the predicted box's height and width to the true box's (quartiles in brackets).

    python benchmarks/box_fit.py --model A.onnx [--model B.onnx] (--synth DROP ... [--split val] | --coco SPLIT)

Made to see what the rotation augmentation does (`train-detector --degrees`): a turned box is
the bounding box of the turned one, so a model trained on turned flat boxes predicts them tall.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from pycocotools import mask as coco_mask
from rich.console import Console
from rich.table import Table

from roverpipeline.training.eval_detector import LabelledImage, coco_images, detected, synth_images
from rovervision.detect import Detector, DetectorConfig

MIN_SCORE = 0.1
MIN_OVERLAP = 0.1


def xywh(boxes: np.ndarray) -> np.ndarray:
    """(x, y, width, height) rows, as COCO writes boxes, of (x0, y0, x1, y1) rows."""
    return np.column_stack([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]])


def best_overlaps(truth: np.ndarray, predicted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each true box (x0, y0, x1, y1 rows), the IoU of the prediction that overlaps it most
    and that prediction's box (NaN where there is none)."""
    if len(predicted) == 0:
        return np.zeros(len(truth)), np.full((len(truth), 4), np.nan)
    iou = coco_mask.iou(xywh(truth), xywh(predicted), [0] * len(predicted))
    best = iou.argmax(axis=1)
    return iou[np.arange(len(truth)), best], predicted[best]


def fits(model: Path, images: list[LabelledImage]) -> dict[str, np.ndarray]:
    """class -> rows (IoU, height ratio, width ratio) of every true box of that class."""
    detector = Detector(model, DetectorConfig(score_threshold=MIN_SCORE, threads=2))
    rows: dict[str, list[np.ndarray]] = {name: [] for name in detector.classes}
    for image, _, found in detected(detector, images):
        for name in detector.classes:
            truth = np.array([t.box for t in image.truth if t.cls == name]).reshape(-1, 4)
            if not len(truth):
                continue
            predicted = np.array([d.box for d in found if d.cls == name]).reshape(-1, 4)
            iou, best = best_overlaps(truth, predicted)
            ratio = xywh(best)[:, 2:] / xywh(truth)[:, 2:]
            rows[name].append(np.column_stack([iou, ratio[:, 1], ratio[:, 0]]))
    return {name: np.concatenate(r) for name, r in rows.items() if r}


def median_cell(values: np.ndarray) -> str:
    if not len(values):
        return "-"
    q25, q50, q75 = np.quantile(values, [0.25, 0.5, 0.75])
    return f"{q50:.2f} ({q25:.2f}-{q75:.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, action="append", required=True)
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--synth", type=Path, action="append")
    source.add_argument("--coco", type=Path)
    parser.add_argument("--split", default="test", help="which split of --synth (default test)")
    args = parser.parse_args()
    if args.coco:
        images, data = coco_images(args.coco), str(args.coco)
    else:
        images = [i for drop in args.synth for i in synth_images(drop, args.split)]
        data = f"{', '.join(d.name for d in args.synth)} ({args.split})"
    table = Table(
        title=f"box fit on {data}: {len(images)} images, predictions at score >= {MIN_SCORE}"
    )
    for column in ("model", "class", "true", "overlapped", "IoU >= 0.5", "IoU", "height", "width"):
        table.add_column(column, justify="left" if column in ("model", "class") else "right")
    for model in args.model:
        for name, rows in fits(model, images).items():
            hit = rows[rows[:, 0] >= MIN_OVERLAP]
            table.add_row(
                model.name,
                name,
                str(len(rows)),
                f"{len(hit) / len(rows):.2f}",
                f"{np.mean(rows[:, 0] >= 0.5):.2f}",
                median_cell(hit[:, 0]),
                median_cell(hit[:, 1]),
                median_cell(hit[:, 2]),
            )
    Console(width=130).print(table)


if __name__ == "__main__":
    main()
