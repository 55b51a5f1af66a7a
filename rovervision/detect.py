"""Stage 3's science: find craters, rocks and artifacts in NavCam images with a YOLO model
served by onnxruntime (no torch, no Ultralytics: this is the path that would fly).

The ONNX file is an Ultralytics YOLO export: input (B, 3, S, S) in 0..1, output
(B, 4 + classes, anchors) with box centre, width and height in input pixels and one
sigmoid score per class. Its metadata names the classes and the input size, so a model
trained on other classes or at another size needs no code change.
"""

from __future__ import annotations

import ast
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from rovervision.onnx_session import file_sha256, open_session

PAD_GREY = 114  # Ultralytics' letterbox fill; the model was trained on it

# Told the name of each step of a stage as it ends: how the onboard chain profiles itself.
Lap = Callable[[str], None]

# the steps Detector.detect tells its `lap`
STEP_PREPROCESS = "detect: preprocessing"
STEP_INFERENCE = "detect: onnxruntime"
STEP_DECODE = "detect: decode + NMS"


def no_lap(step: str) -> None:
    """A `Lap` that keeps nothing: the stages' default, where nobody profiles."""


@dataclass(frozen=True)
class Detection:
    """One object found in one image: its class, score and box in image pixels."""

    cls: str
    score: float
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def box(self) -> tuple[float, float, float, float]:
        return (self.x0, self.y0, self.x1, self.y1)


# Class-wise NMS overlap: chosen by mAP50 on the validation sets (synthetic val sites and
# Chang'e valid) with benchmarks/nms_sweep.py; the shipped detector's card has the sweep.
NMS_IOU = 0.5


@dataclass(frozen=True)
class DetectorConfig:
    """Decoding thresholds and onnxruntime threads (thresholds are part of stage keys)."""

    score_threshold: float = 0.25
    iou_threshold: float = NMS_IOU
    max_detections: int = 300
    threads: int = 1


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the square model input: scale, then pad.

    Each side is rounded to whole pixels on its own, so the scale each axis really got
    (`gain_x`, `gain_y`) can differ slightly from `letterbox_scale`; boxes map back by those.
    """

    pad_x: float
    pad_y: float
    gain_x: float
    gain_y: float

    def to_image(self, boxes: np.ndarray, width: int, height: int) -> np.ndarray:
        """Input-pixel (x0, y0, x1, y1) boxes back in image pixels, clipped to the image."""
        out = boxes.copy()
        out[:, [0, 2]] = (out[:, [0, 2]] - self.pad_x) / self.gain_x
        out[:, [1, 3]] = (out[:, [1, 3]] - self.pad_y) / self.gain_y
        out[:, [0, 2]] = out[:, [0, 2]].clip(0, width)
        out[:, [1, 3]] = out[:, [1, 3]].clip(0, height)
        return out


def letterbox_scale(height: int, width: int, size: int) -> float:
    """How much an image is scaled to fit the model's `size` x `size` input."""
    return min(size / height, size / width)


def letterbox(image: np.ndarray, size: int) -> tuple[np.ndarray, Letterbox]:
    """The grey image scaled to fit `size` x `size`, centred on grey padding, as Ultralytics does."""
    height, width = image.shape[:2]
    scale = letterbox_scale(height, width, size)
    new_w, new_h = max(round(width * scale), 1), max(round(height * scale), 1)
    resized = image
    if (new_w, new_h) != (width, height):
        resized = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    pad_x, pad_y = (size - new_w) / 2, (size - new_h) / 2
    top, left = round(pad_y - 0.1), round(pad_x - 0.1)
    canvas = np.full((size, size), PAD_GREY, np.uint8)
    canvas[top : top + new_h, left : left + new_w] = resized
    return canvas, Letterbox(left, top, new_w / width, new_h / height)


def to_grey8(image: np.ndarray) -> np.ndarray:
    """A uint8 single-channel view of a NavCam image (16-bit data is scaled down)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2:
        raise ValueError(f"detector needs a grey or BGR image, got shape {image.shape}")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.dtype != np.uint8:
        raise ValueError(f"detector needs an 8- or 16-bit image, got {image.dtype}")
    return image


def decode(
    output: np.ndarray, classes: Sequence[str], conf: DetectorConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One image's raw (4 + classes, anchors) output to kept (boxes xyxy, scores, class ids).

    Each anchor keeps its best class; NMS runs per class (a crater may hold a rock).
    """
    if output.shape[0] != 4 + len(classes):
        raise ValueError(
            f"model output has {output.shape[0]} rows, expected 4 + {len(classes)} classes"
        )
    scores_all = output[4:]
    class_ids = scores_all.argmax(axis=0)
    scores = scores_all[class_ids, np.arange(scores_all.shape[1])]
    keep = scores >= conf.score_threshold
    cx, cy, w, h = output[:4, keep]
    scores, class_ids = scores[keep], class_ids[keep]
    if scores.size == 0:
        return np.zeros((0, 4), np.float32), scores, class_ids
    xywh = np.stack([cx - w / 2, cy - h / 2, w, h], axis=1)
    kept = cv2.dnn.NMSBoxesBatched(
        xywh.tolist(),
        scores.tolist(),
        class_ids.tolist(),
        conf.score_threshold,
        conf.iou_threshold,
    )
    kept = np.asarray(kept, dtype=np.int64).reshape(-1)
    kept = kept[np.argsort(-scores[kept], kind="stable")][: conf.max_detections]
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)[kept]
    return boxes, scores[kept], class_ids[kept]


def _model_metadata(session: ort.InferenceSession, path: Path) -> tuple[tuple[str, ...], int]:
    """Class names (in id order) and the square input size, from the model's metadata."""
    meta = session.get_modelmeta().custom_metadata_map
    try:
        names = ast.literal_eval(meta["names"])
        size = ast.literal_eval(meta["imgsz"])
    except (KeyError, ValueError, SyntaxError) as err:
        raise ValueError(
            f"{path}: not a YOLO detector export (no readable 'names'/'imgsz' metadata: {err})"
        ) from None
    if not isinstance(names, dict) or sorted(names) != list(range(len(names))):
        raise ValueError(f"{path}: class names metadata {meta['names']!r} is not {{0: name, ...}}")
    if isinstance(size, int):
        size = [size, size]
    if len(size) != 2 or size[0] != size[1]:
        raise ValueError(f"{path}: input size {size} is not square")
    return tuple(str(names[i]) for i in range(len(names))), int(size[0])


class Detector:
    """A YOLO ONNX model ready to run: the session, its classes and input size, its sha256."""

    def __init__(self, model_path: str | Path, conf: DetectorConfig | None = None) -> None:
        self.path = Path(model_path)
        self.conf = conf or DetectorConfig()
        self.session = open_session(self.path, self.conf.threads, "detector model")
        self.classes, self.input_size = _model_metadata(self.session, self.path)
        model_input = self.session.get_inputs()[0]
        self._input_name = model_input.name
        batch, channels = model_input.shape[:2]
        self.max_batch = batch if isinstance(batch, int) and batch > 0 else None
        if channels not in (1, 3):
            raise ValueError(f"{self.path}: input has {channels} channels, not 1 (grey) or 3")
        self.channels = channels  # Ultralytics exports 3; a grey-folded build takes 1
        self.sha256 = file_sha256(self.path)

    def _run(self, batch: np.ndarray) -> np.ndarray:
        """The raw outputs of a batch of any length, in chunks of a fixed-batch model's size
        (the last chunk padded with blank inputs whose outputs are dropped)."""
        if self.max_batch is None or self.max_batch == len(batch):
            return self.session.run(None, {self._input_name: batch})[0]
        step = self.max_batch
        parts = []
        for i in range(0, len(batch), step):
            chunk = batch[i : i + step]
            if len(chunk) < step:
                blank = np.zeros((step - len(chunk), *chunk.shape[1:]), chunk.dtype)
                chunk = np.concatenate([chunk, blank])
            parts.append(self.session.run(None, {self._input_name: chunk})[0][: len(batch) - i])
        return np.concatenate(parts)

    def preprocess(self, greys: Sequence[np.ndarray]) -> tuple[np.ndarray, list[Letterbox]]:
        """The model's input batch for grey uint8 images (letterboxed, 0..1, grey on each of
        the model's channels) and how each was fitted: what calibration of a quantized build
        feeds too."""
        boxes_in, fits = zip(*(letterbox(grey, self.input_size) for grey in greys), strict=True)
        size = self.input_size
        batch = np.empty((len(greys), self.channels, size, size), np.float32)
        np.divide(np.stack(boxes_in)[:, None], np.float32(255), out=batch)
        return batch, list(fits)

    def detect(self, images: Sequence[np.ndarray], *, lap: Lap = no_lap) -> list[list[Detection]]:
        """Detections for each image, all images in one batch (both of a stereo pair);
        `lap` is told each step as it ends."""
        if not images:
            return []
        greys = [to_grey8(image) for image in images]
        batch, fits = self.preprocess(greys)
        lap(STEP_PREPROCESS)
        outputs = self._run(batch)
        lap(STEP_INFERENCE)
        results = []
        for grey, fit, output in zip(greys, fits, outputs, strict=True):
            boxes, scores, class_ids = decode(output, self.classes, self.conf)
            boxes = fit.to_image(boxes, grey.shape[1], grey.shape[0])
            results.append(
                [
                    Detection(self.classes[c], s, *b)
                    for b, s, c in zip(boxes.tolist(), scores.tolist(), class_ids, strict=True)
                ]
            )
            lap(STEP_DECODE)
        return results
