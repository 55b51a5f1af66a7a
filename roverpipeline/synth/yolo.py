"""The truth of a synthetic drop as a YOLO detection dataset, split by site.

DIR/yolo/data.yaml               classes and split folders (relative: the folder moves)
DIR/yolo/images/<split>/<product>.png   CLAHE-enhanced, as the detect stage sees them
DIR/yolo/labels/<split>/<product>.txt   one "class cx cy w h" line per object, normalized
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from roverpipeline.synth.objects import CLASSES, CRATER
from roverpipeline.synth.truth import VisibleObject
from rovervision.enhance import clahe

# The labelling policy. The detector sees a frame shrunk to its 480 px input, where a box
# under 7.5 px across (the square root of its area; 16 px of a 1024 px frame) is about the
# smallest thing a stride-8 head can learn, and about what a person labelling the frame still
# marks (the Chang'e labels go as small). Things seen at a grazing angle are flat, so the short
# side may be half that. A crater is a dent, seen only by the shadow in its bowl or by its
# walls: most are shallow, degraded dents that, under a sun higher than their walls are steep,
# are no different from the plain around them in the frame, and a detector trained on them
# learns noise. Looked at crater by crater: with 15 % of the visible bowl in shadow it is a
# dark pool one sees, even foreshortened to a streak a few px tall; under 10 % it is mostly
# nothing. Under the lowest suns the grain alone shadows part of the flat plain too (14-22 % at
# 6 deg on a test site), and a bowl darkened only that much is the plain again: so the 15 %
# counts the bowl's shadow beyond the plain's own share in the same frame, as a share of what
# the plain leaves lit. A bowl without that much shadow is still seen when its walls are lit
# or shaded unlike the plain around it: a `bowl_contrast` of 0.4 or more is a dent one sees,
# under 0.2 mostly nothing (on held-out sites, about half of a detector's confident crater
# boxes fell on such craters when only the shadow rule labelled them). So a crater is labelled
# by either sign. Smaller or unseen objects stay in the truth tables, not in the detection set.
DETECTOR_INPUT_PX = 480
MIN_BOX_INPUT_PX = 7.5
MIN_VISIBLE_PX = 30
MAX_OCCLUSION = 0.85
MIN_CRATER_SHADOW = 0.15
MIN_CRATER_CONTRAST = 0.4


@dataclass(frozen=True)
class YoloExample:
    """One image with its split and its (class, visible box) labels."""

    product: str
    png: bytes
    split: str
    boxes: tuple[tuple[str, tuple[int, int, int, int]], ...]
    size: tuple[int, int]


def crater_shadow_excess(shadowed: float, plain_shadowed: float) -> float:
    """The share of a bowl in shadow that the plain's own shadow does not explain: 0 or less when
    the bowl is no darker than the plain of its frame, the bowl's whole share when the plain
    casts none."""
    if plain_shadowed >= 1.0:
        return 0.0
    return (shadowed - plain_shadowed) / (1.0 - plain_shadowed)


def keep_for_training(
    seen: VisibleObject,
    image_size: tuple[int, int],
    cls: str,
    plain_shadowed: float,
    contrast: float,
) -> bool:
    """Objects a detector should be asked to find: big enough at its input, not mostly hidden,
    and a crater only with a bowl more shadowed than the plain of its frame (plain_shadowed:
    the frame's `plain_shadow_share`) or unlike the plain around it (contrast: its
    `bowl_contrast`; other classes ignore it)."""
    x0, y0, x1, y1 = seen.box
    min_box = MIN_BOX_INPUT_PX * max(image_size) / DETECTOR_INPUT_PX
    width, height = x1 - x0 + 1, y1 - y0 + 1
    big = (width * height) ** 0.5 >= min_box and min(width, height) >= min_box / 2
    big = big and seen.visible_px >= MIN_VISIBLE_PX
    seen_as_crater = (
        cls != CRATER
        or crater_shadow_excess(seen.shadowed, plain_shadowed) >= MIN_CRATER_SHADOW
        or contrast >= MIN_CRATER_CONTRAST
    )
    return big and seen_as_crater and seen.occlusion <= MAX_OCCLUSION


def label_lines(example: YoloExample) -> str:
    width, height = example.size
    lines = []
    for cls, (x0, y0, x1, y1) in example.boxes:
        cx, cy = (x0 + x1 + 1) / 2 / width, (y0 + y1 + 1) / 2 / height
        w, h = (x1 - x0 + 1) / width, (y1 - y0 + 1) / height
        lines.append(f"{CLASSES.index(cls)} {cx:.6f} {cy:.6f} {w:.6f} {h:.6f}")
    return "".join(line + "\n" for line in lines)


def write_yolo(root: Path, examples: Sequence[YoloExample]) -> list[Path]:
    """Write the dataset under root/yolo; returns its files relative to root."""
    base = root / "yolo"
    files = []
    for example in examples:
        image = cv2.imdecode(np.frombuffer(example.png, np.uint8), cv2.IMREAD_UNCHANGED)
        enhanced = cv2.imencode(".png", clahe(image))[1].tobytes()
        for kind, data in (("images", enhanced), ("labels", label_lines(example).encode())):
            suffix = ".png" if kind == "images" else ".txt"
            path = base / kind / example.split / f"{example.product}{suffix}"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
            files.append(path.relative_to(root))
    splits = sorted({e.split for e in examples})
    yaml = [
        "# rover-vision synthetic NavCam detection set, split by site",
        f"nc: {len(CLASSES)}",
        "names:",
    ]
    yaml += [f"  {i}: {name}" for i, name in enumerate(CLASSES)]
    yaml += [f"{split}: images/{split}" for split in ("train", "val", "test") if split in splits]
    (base / "data.yaml").write_text("\n".join(yaml) + "\n")
    files.append((base / "data.yaml").relative_to(root))
    return files
