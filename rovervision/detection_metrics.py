"""Detection scores the way the field reports them: COCO mAP (pycocotools), plus precision
and recall at the score threshold the pipeline actually runs with.

mAP is computed over all detections down to a low score (the standard); precision and
recall are counted from the same IoU-0.5 matches, keeping only detections at or above the
operating threshold, so they say what the `detections` table will hold.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from rovervision.detect import Detection

Box = tuple[float, float, float, float]
MAX_DETECTIONS = 300


@dataclass(frozen=True)
class TruthBox:
    """One labelled object: class and (x0, y0, x1, y1) in image pixels."""

    cls: str
    box: Box


def _coco_sets(
    truths: Mapping[str, Sequence[TruthBox]],
    predictions: Mapping[str, Sequence[Detection]],
    classes: Sequence[str],
) -> tuple[COCO, COCO]:
    images = [{"id": i + 1, "file_name": name} for i, name in enumerate(truths)]
    ids = {name: i + 1 for i, name in enumerate(truths)}
    category = {name: i + 1 for i, name in enumerate(classes)}
    gt_annotations = []
    for name, boxes in truths.items():
        for t in boxes:
            x0, y0, x1, y1 = t.box
            gt_annotations.append(
                {
                    "id": len(gt_annotations) + 1,
                    "image_id": ids[name],
                    "category_id": category[t.cls],
                    "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "area": (x1 - x0) * (y1 - y0),
                    "iscrowd": 0,
                }
            )
    dt_annotations = []
    for name, found in predictions.items():
        if name not in ids:
            raise ValueError(f"predictions for {name!r}, which has no truth entry")
        for d in found:
            dt_annotations.append(
                {
                    "id": len(dt_annotations) + 1,
                    "image_id": ids[name],
                    "category_id": category[d.cls],
                    "bbox": [d.x0, d.y0, d.x1 - d.x0, d.y1 - d.y0],
                    "area": (d.x1 - d.x0) * (d.y1 - d.y0),
                    "score": d.score,
                    "iscrowd": 0,
                }
            )
    cats = [{"id": i, "name": name} for name, i in category.items()]
    gt, dt = COCO(), COCO()
    gt.dataset = {"images": images, "annotations": gt_annotations, "categories": cats}
    dt.dataset = {"images": images, "annotations": dt_annotations, "categories": cats}
    with contextlib.redirect_stdout(io.StringIO()):
        gt.createIndex()
        dt.createIndex()
    return gt, dt


def _ap(precision: np.ndarray) -> float:
    """Mean of COCO's interpolated precision over recall points (and IoUs), -1 = no truth."""
    valid = precision[precision > -1]
    return float(valid.mean()) if valid.size else float("nan")


def score_detections(
    truths: Mapping[str, Sequence[TruthBox]],
    predictions: Mapping[str, Sequence[Detection]],
    classes: Sequence[str],
    score_threshold: float,
) -> dict:
    """mAP50, mAP50-95, precision and recall (at `score_threshold`), overall and per class.

    Overall figures are means over the classes that have truth boxes; precision and recall
    overall count every box. Every image to score must be a key of `truths` (an image
    with no objects maps to an empty list).
    """
    gt, dt = _coco_sets(truths, predictions, classes)
    evaluator = COCOeval(gt, dt, "bbox")
    evaluator.params.maxDets = [1, 10, MAX_DETECTIONS]
    evaluator.params.areaRng = [evaluator.params.areaRng[0]]  # all sizes
    evaluator.params.areaRngLbl = ["all"]
    with contextlib.redirect_stdout(io.StringIO()):
        evaluator.evaluate()
        evaluator.accumulate()
    precision = evaluator.eval["precision"][:, :, :, 0, -1]  # [iou, recall, class]
    tp = np.zeros(len(classes), int)
    fp = np.zeros(len(classes), int)
    n_truth = np.zeros(len(classes), int)
    for entry in evaluator.evalImgs:
        if entry is None:
            continue
        k = evaluator.params.catIds.index(entry["category_id"])
        n_truth[k] += int((~np.asarray(entry["gtIgnore"], bool)).sum())
        scores = np.asarray(entry["dtScores"])
        kept = scores >= score_threshold
        matched = np.asarray(entry["dtMatches"])[0] > 0  # IoU 0.5
        ignored = np.asarray(entry["dtIgnore"])[0].astype(bool)
        tp[k] += int((kept & matched & ~ignored).sum())
        fp[k] += int((kept & ~matched & ~ignored).sum())

    def four(ap50: float, ap: float, t: int, f: int, n: int) -> dict:
        return {
            "map50": ap50,
            "map50_95": ap,
            "precision": t / (t + f) if t + f else 0.0,
            "recall": t / n if n else float("nan"),
        }

    per_class = {
        name: four(_ap(precision[0, :, k]), _ap(precision[:, :, k]), tp[k], fp[k], n_truth[k])
        for k, name in enumerate(classes)
    }
    present = [name for k, name in enumerate(classes) if n_truth[k]]
    overall = four(
        float(np.mean([per_class[c]["map50"] for c in present])) if present else float("nan"),
        float(np.mean([per_class[c]["map50_95"] for c in present])) if present else float("nan"),
        int(tp.sum()),
        int(fp.sum()),
        int(n_truth.sum()),
    )
    return {
        **overall,
        "per_class": per_class,
        "n_images": len(truths),
        "n_truth": {name: int(n_truth[k]) for k, name in enumerate(classes)},
        "score_threshold": score_threshold,
    }
