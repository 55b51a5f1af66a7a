"""Scoring a detector ONNX model on labelled images, exactly as the pipeline would run it:
grey, CLAHE (the enhance stage's parameters), the onnxruntime detector, then COCO mAP and
precision/recall at the operating threshold. Two label sources:

- a COCO split folder (`_annotations.coco.json` beside its images), classes mapped as for
  training (rock + boulder -> rock; rocky region and rover path dropped);
- a synthetic drop (`rover-vision synth --out DIR`): raw frames from DIR/nav, labels from
  the drop's YOLO export of one split (held-out sites: test), i.e. its labelling policy.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from roverpipeline.synth.objects import CLASSES
from roverpipeline.training.detector_dataset import (
    CATEGORY_MAP,
    check_annotated_size,
    coco_box,
    read_coco,
    read_grey,
    write_png,
)
from rovervision.detect import NMS_IOU, Detection, Detector, DetectorConfig, letterbox_scale
from rovervision.detection_metrics import MAX_DETECTIONS, TruthBox, score_detections
from rovervision.enhance import clahe

MAP_SCORE_THRESHOLD = 0.001  # mAP ranks every detection (as COCO and Ultralytics' val do)
TRUE_COLOUR = (80, 220, 80)
PREDICTED_COLOURS = {"crater": (60, 170, 255), "rock": (255, 120, 60), "artifact": (200, 80, 255)}


@dataclass(frozen=True)
class LabelledImage:
    """One image to score: a name, where its pixels are, its true boxes and, where the
    labels say, the (width, height) they were drawn on."""

    name: str
    path: Path
    truth: tuple[TruthBox, ...]
    size: tuple[int, int] | None = None


def coco_images(folder: Path) -> list[LabelledImage]:
    """The images of one COCO split folder and their mapped boxes."""
    annotations_file = folder / "_annotations.coco.json"
    if not annotations_file.is_file():
        raise FileNotFoundError(f"{folder}: no _annotations.coco.json (give one split folder)")
    coco, names = read_coco(annotations_file)
    try:
        by_image: dict[int, list[TruthBox]] = {image["id"]: [] for image in coco["images"]}
        sizes = {image["id"]: (image["width"], image["height"]) for image in coco["images"]}
        for a in coco["annotations"]:
            name = names[a["category_id"]]
            box = coco_box(a["bbox"], *sizes[a["image_id"]])
            if name not in CATEGORY_MAP or box is None:  # rocky region, rover path; slivers
                continue
            by_image[a["image_id"]].append(TruthBox(CATEGORY_MAP[name], box))
        return [
            LabelledImage(
                image["file_name"],
                folder / image["file_name"],
                tuple(by_image[image["id"]]),
                sizes[image["id"]],
            )
            for image in coco["images"]
        ]
    except (KeyError, TypeError) as err:
        raise ValueError(f"{annotations_file}: not a COCO detection file ({err!r})") from None


def synth_images(root: Path, split: str = "test") -> list[LabelledImage]:
    """The frames of one split of a synthetic drop, with the boxes of its YOLO export."""
    labels = root / "yolo" / "labels" / split
    if not labels.is_dir():
        raise FileNotFoundError(f"{root}: no yolo/labels/{split} (a `rover-vision synth` output?)")
    frames = {p.stem: p for p in (root / "nav" / "data").rglob("*.png")}
    images = []
    for label in sorted(labels.glob("*.txt")):
        if label.stem not in frames:
            raise FileNotFoundError(f"{label}: no frame {label.stem}.png under {root / 'nav'}")
        height, width = read_grey(frames[label.stem]).shape
        boxes = []
        for number, line in enumerate(label.read_text().splitlines(), 1):
            try:
                cls, cx, cy, w, h = line.split()
                if not 0 <= int(cls) < len(CLASSES):
                    raise IndexError(cls)
                cx, w = float(cx) * width, float(w) * width
                cy, h = float(cy) * height, float(h) * height
                boxes.append(
                    TruthBox(CLASSES[int(cls)], (cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
                )
            except (ValueError, IndexError):
                raise ValueError(f"{label}:{number}: not a 'class cx cy w h' line") from None
        images.append(LabelledImage(label.stem, frames[label.stem], tuple(boxes)))
    if not images:
        raise FileNotFoundError(f"{labels}: no label files")
    return images


def _overlay(image: np.ndarray, truth: tuple[TruthBox, ...], found: list[Detection]) -> np.ndarray:
    canvas = cv2.cvtColor(
        image if image.dtype == np.uint8 else (image >> 8).astype(np.uint8), cv2.COLOR_GRAY2BGR
    )
    thickness = max(1, image.shape[1] // 400)
    for t in truth:
        x0, y0, x1, y1 = map(round, t.box)
        cv2.rectangle(canvas, (x0, y0), (x1, y1), TRUE_COLOUR, thickness)
    for d in found:
        x0, y0, x1, y1 = map(round, d.box)
        colour = PREDICTED_COLOURS.get(d.cls, (255, 255, 255))
        cv2.rectangle(canvas, (x0, y0), (x1, y1), colour, thickness)
        cv2.putText(
            canvas,
            f"{d.cls[0]}{d.score:.2f}",
            (x0, max(10, y0 - 3)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35 * thickness,
            colour,
            1,
            cv2.LINE_AA,
        )
    return canvas


def detected(
    detector: Detector, images: list[LabelledImage]
) -> Iterator[tuple[LabelledImage, np.ndarray, list[Detection]]]:
    """Each image with its CLAHE-enhanced pixels and what the detector finds in them."""
    for image in images:
        pixels = read_grey(image.path)
        if image.size:
            check_annotated_size(pixels, image.path, *image.size)
        enhanced = clahe(pixels)
        yield image, enhanced, detector.detect([enhanced])[0]


def evaluate_model(
    model: Path,
    images: list[LabelledImage],
    *,
    score_threshold: float = 0.25,
    iou_threshold: float = NMS_IOU,
    threads: int = 2,
    overlay: Path | None = None,
) -> dict:
    """The scores of `model` on `images` (see rovervision.detection_metrics; sizes banded at
    the model's input), with the model's sha256; with `overlay`, one PNG per image with true
    (green) and predicted boxes."""
    seen: dict[str, Path] = {}
    for image in images:
        if image.name in seen:
            raise ValueError(f"{image.path}: named {image.name!r} like {seen[image.name]}")
        seen[image.name] = image.path
    detector = Detector(
        model,
        DetectorConfig(MAP_SCORE_THRESHOLD, iou_threshold, MAX_DETECTIONS, threads),
    )
    truths, predictions, input_scale = {}, {}, {}
    if overlay:
        overlay.mkdir(parents=True, exist_ok=True)
    for image, enhanced, found in detected(detector, images):
        truths[image.name] = image.truth
        predictions[image.name] = found
        input_scale[image.name] = letterbox_scale(*enhanced.shape[:2], detector.input_size)
        if overlay:
            shown = [d for d in found if d.score >= score_threshold]
            out = overlay / f"{Path(image.name).stem}.png"
            write_png(out, _overlay(enhanced, image.truth, shown))
    scores = score_detections(truths, predictions, detector.classes, score_threshold, input_scale)
    return {**scores, "model_sha256": detector.sha256, "iou_threshold": iou_threshold}


def json_safe(value: object) -> object:
    """Scores with NaN (a class with no true boxes, a figure with nothing to score) as null,
    which strict JSON can hold, in dicts and lists (an IQR pair) alike."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and math.isnan(value):
        return None
    return value
