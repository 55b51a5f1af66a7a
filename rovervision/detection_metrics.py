"""Detection scores the way the field reports them: COCO mAP (pycocotools), plus precision
and recall at the score threshold the pipeline actually runs with.

mAP is computed over all detections down to a low score (the standard); precision and
recall are counted from the same IoU-0.5 matches, keeping only detections at or above the
operating threshold, so they say what the `detections` table will hold.

By size, as COCO's AP small/medium/large but measured where the network sees the object:
box area in pixels of the model's input (after letterboxing), so a 1024 px frame and a
432 px one are banded alike. Inside a band, truth of other sizes and unmatched detections
of other sizes are ignored (COCO's rule), so a band's score is neither helped nor hurt by
objects outside it.
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from rovervision.detect import Detection

Box = tuple[float, float, float, float]
MAX_DETECTIONS = 300
SIZE_BANDS = {  # box area at the model input, px^2: (from, to; COCO counts both ends)
    "small": (0.0, 16.0**2),
    "medium": (16.0**2, 48.0**2),
    "large": (48.0**2, math.inf),
}


@dataclass(frozen=True)
class TruthBox:
    """One labelled object: class and (x0, y0, x1, y1) in image pixels."""

    cls: str
    box: Box


def _coco_sets(
    truths: Mapping[str, Sequence[TruthBox]],
    predictions: Mapping[str, Sequence[Detection]],
    classes: Sequence[str],
    input_scale: Mapping[str, float],
) -> tuple[COCO, COCO]:
    images = [{"id": i + 1, "file_name": name} for i, name in enumerate(truths)]
    ids = {name: i + 1 for i, name in enumerate(truths)}
    category = {name: i + 1 for i, name in enumerate(classes)}
    gt_annotations = []
    for name, boxes in truths.items():
        area_scale = input_scale.get(name, 1.0) ** 2
        for t in boxes:
            if t.cls not in category:
                raise ValueError(f"{name}: true class {t.cls!r} is not one of {list(classes)}")
            x0, y0, x1, y1 = t.box
            gt_annotations.append(
                {
                    "id": len(gt_annotations) + 1,
                    "image_id": ids[name],
                    "category_id": category[t.cls],
                    "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "area": (x1 - x0) * (y1 - y0) * area_scale,
                    "iscrowd": 0,
                }
            )
    dt_annotations = []
    for name, found in predictions.items():
        if name not in ids:
            raise ValueError(f"predictions for {name!r}, which has no truth entry")
        area_scale = input_scale.get(name, 1.0) ** 2
        for d in found:
            dt_annotations.append(
                {
                    "id": len(dt_annotations) + 1,
                    "image_id": ids[name],
                    "category_id": category[d.cls],
                    "bbox": [d.x0, d.y0, d.x1 - d.x0, d.y1 - d.y0],
                    "area": (d.x1 - d.x0) * (d.y1 - d.y0) * area_scale,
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


def _summary(
    precision: np.ndarray, tp: np.ndarray, fp: np.ndarray, n: np.ndarray, classes: Sequence[str]
) -> tuple[dict, dict]:
    """Overall and per-class four figures of one size band ([iou, recall, class] precision)."""

    def four(ap50: float, ap: float, t: int, f: int, n_true: int) -> dict:
        return {
            "map50": ap50,
            "map50_95": ap,
            "precision": t / (t + f) if t + f else 0.0,
            "recall": t / n_true if n_true else float("nan"),
        }

    per_class = {
        name: four(_ap(precision[0, :, k]), _ap(precision[:, :, k]), tp[k], fp[k], n[k])
        for k, name in enumerate(classes)
    }
    present = [name for k, name in enumerate(classes) if n[k]]
    overall = four(
        float(np.mean([per_class[c]["map50"] for c in present])) if present else float("nan"),
        float(np.mean([per_class[c]["map50_95"] for c in present])) if present else float("nan"),
        int(tp.sum()),
        int(fp.sum()),
        int(n.sum()),
    )
    return overall, per_class


def score_detections(
    truths: Mapping[str, Sequence[TruthBox]],
    predictions: Mapping[str, Sequence[Detection]],
    classes: Sequence[str],
    score_threshold: float,
    input_scale: Mapping[str, float] | None = None,
) -> dict:
    """mAP50, mAP50-95, precision and recall (at `score_threshold`), overall, per class and
    per size band (`by_size`, see SIZE_BANDS).

    Overall figures are means over the classes that have truth boxes; precision and recall
    overall count every box. Every image to score must be a key of `truths` (an image
    with no objects maps to an empty list). `input_scale` maps an image to the factor from
    its pixels to the model input's (the letterbox scale); an image it leaves out is banded
    at its own pixels.
    """
    gt, dt = _coco_sets(truths, predictions, classes, input_scale or {})
    evaluator = COCOeval(gt, dt, "bbox")
    evaluator.params.maxDets = [1, 10, MAX_DETECTIONS]
    bands = [[0.0, math.inf], *map(list, SIZE_BANDS.values())]
    evaluator.params.areaRng = bands
    evaluator.params.areaRngLbl = ["all", *SIZE_BANDS]
    with contextlib.redirect_stdout(io.StringIO()):
        evaluator.evaluate()
        evaluator.accumulate()
    shape = (len(bands), len(classes))
    tp, fp, n_truth = np.zeros(shape, int), np.zeros(shape, int), np.zeros(shape, int)
    for entry in evaluator.evalImgs:
        if entry is None:
            continue
        a = bands.index(list(entry["aRng"]))
        k = evaluator.params.catIds.index(entry["category_id"])
        n_truth[a, k] += int((~np.asarray(entry["gtIgnore"], bool)).sum())
        kept = np.asarray(entry["dtScores"]) >= score_threshold
        matched = np.asarray(entry["dtMatches"])[0] > 0  # IoU 0.5
        ignored = np.asarray(entry["dtIgnore"])[0].astype(bool)
        tp[a, k] += int((kept & matched & ~ignored).sum())
        fp[a, k] += int((kept & ~matched & ~ignored).sum())
    precision = evaluator.eval["precision"][:, :, :, :, -1]  # [iou, recall, class, band]
    summaries = [
        _summary(precision[..., a], tp[a], fp[a], n_truth[a], classes) for a in range(len(bands))
    ]
    overall, per_class = summaries[0]
    by_size = {
        band: {
            **band_overall,
            "n_truth": int(n_truth[a + 1].sum()),
            "per_class": {
                name: {**band_class[name], "n_truth": int(n_truth[a + 1, k])}
                for k, name in enumerate(classes)
            },
        }
        for a, (band, (band_overall, band_class)) in enumerate(
            zip(SIZE_BANDS, summaries[1:], strict=True)
        )
    }
    return {
        **overall,
        "per_class": per_class,
        "n_images": len(truths),
        "n_truth": {name: int(n_truth[0, k]) for k, name in enumerate(classes)},
        "score_threshold": score_threshold,
        "by_size": by_size,
        "size_bands_px2": {  # [from, to]; null: no upper bound
            band: [lo, None if math.isinf(hi) else hi] for band, (lo, hi) in SIZE_BANDS.items()
        },
    }
