"""The detector's training data: real labelled lunar images (COCO) as a grey YOLO dataset.

The Chang'e-3/4 "Lunar Scene Analysis" export labels six categories; the detector knows
three. rock and boulder become rock, crater stays crater, artifact stays artifact; rocky
region and rover path are dropped (areas, not objects), and the model card says so. Images
become single-channel PNGs, as NavCam images are, CLAHE-enhanced as the detect stage sees
them. The test split is converted like the
others but is for final evaluation only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from roverpipeline.synth.objects import CLASSES
from rovervision.enhance import clahe

CATEGORY_MAP = {"crater": "crater", "rock": "rock", "boulder": "rock", "artifact": "artifact"}
DROPPED = ("rocky region", "rover path")
MIN_BOX_PX = 1.0
SPLITS = {"train": "train", "valid": "val", "test": "test"}


@dataclass
class ConversionReport:
    """What a conversion kept and dropped, per split, for the model card."""

    images: dict[str, int] = field(default_factory=dict)
    boxes: dict[str, dict[str, int]] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)


def coco_box(
    bbox: list[float], width: int, height: int
) -> tuple[float, float, float, float] | None:
    """A COCO [x, y, w, h] as (x0, y0, x1, y1) clipped to the image (the export's boxes
    overhang it by up to a pixel, a detector's never do); None for a sliver."""
    x, y, w, h = bbox
    x0, y0 = max(0.0, x), max(0.0, y)
    x1, y1 = min(float(width), x + w), min(float(height), y + h)
    if x1 - x0 < MIN_BOX_PX or y1 - y0 < MIN_BOX_PX:
        return None
    return x0, y0, x1, y1


def read_coco(annotations_file: Path) -> tuple[dict, dict[int, str]]:
    """A COCO file and its category names by id; refuses a file that is not COCO JSON and
    categories with no mapping (a renamed one must not silently score against no truth)."""
    try:
        coco = json.loads(annotations_file.read_text())
        names = {c["id"]: c["name"] for c in coco["categories"]}
    except (KeyError, TypeError, ValueError) as err:  # ValueError: not JSON, not UTF-8
        raise ValueError(f"{annotations_file}: not a COCO detection file ({err!r})") from None
    unknown = set(names.values()) - set(CATEGORY_MAP) - set(DROPPED) - {"objects"}
    if unknown:
        raise ValueError(f"{annotations_file}: categories {sorted(unknown)} have no mapping")
    return coco, names


def read_grey(path: Path) -> np.ndarray:
    """A labelled image's pixels as one 8- or 16-bit grey channel, decoded the one way that
    training data and evaluation share (colour converted as the pipeline converts it)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image file")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{path}: does not decode as an image")
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: has {image.dtype} pixels, not 8- or 16-bit")
    if image.ndim == 2:
        return image
    if image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.shape[2] == 4:  # colour or grey, with alpha (OpenCV reads grey + alpha so)
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"{path}: has {image.shape[2]} channels, not 1, 3 or 4")


def check_annotated_size(pixels: np.ndarray, path: Path, width: int, height: int) -> None:
    """Refuse an image whose size is not the one its boxes were drawn on."""
    if pixels.shape[:2] != (height, width):
        raise ValueError(
            f"{path}: is {pixels.shape[1]}x{pixels.shape[0]}, its annotation says {width}x{height}"
        )


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an image, raising (OpenCV only returns False) when it cannot be written."""
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: the image could not be written")


def _yolo_lines(
    annotations: list[dict],
    names: dict[int, str],
    width: int,
    height: int,
    report: ConversionReport,
    split: str,
) -> list[str]:
    lines = []
    for annotation in annotations:
        name = names[annotation["category_id"]]
        if name not in CATEGORY_MAP:
            report.dropped[name] = report.dropped.get(name, 0) + 1
            continue
        box = coco_box(annotation["bbox"], width, height)
        if box is None:
            report.dropped["sliver box"] = report.dropped.get("sliver box", 0) + 1
            continue
        x0, y0, x1, y1 = box
        cls = CATEGORY_MAP[name]
        counts = report.boxes.setdefault(split, {c: 0 for c in CLASSES})
        counts[cls] += 1
        cx, cy = (x0 + x1) / 2 / width, (y0 + y1) / 2 / height
        lines.append(
            f"{CLASSES.index(cls)} {cx:.6f} {cy:.6f} {(x1 - x0) / width:.6f} {(y1 - y0) / height:.6f}"
        )
    return lines


def convert_coco(source: Path, out: Path) -> ConversionReport:
    """Convert the train/valid/test COCO splits under `source` into a YOLO dataset at `out`."""
    report = ConversionReport()
    present = []
    for folder, split in SPLITS.items():
        annotations_file = source / folder / "_annotations.coco.json"
        if not annotations_file.exists():
            continue
        coco, names = read_coco(annotations_file)
        try:
            _convert_split(source / folder, coco, names, out, split, report)
        except (KeyError, TypeError) as err:
            raise ValueError(f"{annotations_file}: not a COCO detection file ({err!r})") from None
        present.append(split)
    if not present:
        raise FileNotFoundError(
            f"{source}: no train/, valid/ or test/ folder with _annotations.coco.json"
        )
    yaml = [
        f"# converted from {source.name} (COCO) by rover-vision",
        f"nc: {len(CLASSES)}",
        "names:",
    ]
    yaml += [f"  {i}: {name}" for i, name in enumerate(CLASSES)]
    yaml += [f"{split}: images/{split}" for split in present]
    (out / "data.yaml").write_text("\n".join(yaml) + "\n")
    return report


def _convert_split(
    folder: Path,
    coco: dict,
    names: dict[int, str],
    out: Path,
    split: str,
    report: ConversionReport,
) -> None:
    """One COCO split folder into out/images/<split> and out/labels/<split>."""
    by_image: dict[int, list[dict]] = {}
    for annotation in coco["annotations"]:
        by_image.setdefault(annotation["image_id"], []).append(annotation)
    (out / "images" / split).mkdir(parents=True, exist_ok=True)
    (out / "labels" / split).mkdir(parents=True, exist_ok=True)
    for image in coco["images"]:
        path = folder / image["file_name"]
        pixels = read_grey(path)
        check_annotated_size(pixels, path, image["width"], image["height"])
        stem = Path(image["file_name"]).stem
        write_png(out / "images" / split / f"{stem}.png", clahe(pixels))
        lines = _yolo_lines(
            by_image.get(image["id"], []), names, image["width"], image["height"], report, split
        )
        (out / "labels" / split / f"{stem}.txt").write_text("".join(line + "\n" for line in lines))
    report.images[split] = len(coco["images"])


def grey_images_only(folder: Path) -> bool:
    """Whether every PNG under `folder` is single-channel (what the detector is trained on)."""
    return all(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).ndim == 2 for p in folder.rglob("*.png"))


__all__ = [
    "CATEGORY_MAP",
    "DROPPED",
    "ConversionReport",
    "check_annotated_size",
    "coco_box",
    "convert_coco",
    "grey_images_only",
    "read_coco",
    "read_grey",
    "write_png",
]
