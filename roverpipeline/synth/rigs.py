"""The camera rigs the synthetic archive can use: the real ISRO NavCam pair and variants.

Variants keep the real pair's geometry and add lens distortion (CAHVOR) or distortion with
a moving entrance pupil (CAHVORE), or are resampled to another image size.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np

from rovervision.camera import CAHVOR, CAHVORE, CameraModel, format_model, parse_model

RIG_KINDS = ("isro", "cahvor", "cahvore")
_NATIVE_SIZE = (1024, 1024)


@dataclass(frozen=True)
class SynthRig:
    """Left and right models (rover frame, metres) and their calibration files for the drop."""

    left: CameraModel
    right: CameraModel
    calibration: dict[str, str]


def _isro(side: str) -> tuple[CameraModel, str]:
    text = (
        resources.files("roverpipeline.synth")
        .joinpath(f"data/ch3_nav_{side}_cahv.txt")
        .read_text("ascii")
    )
    return parse_model(text, units="mm", source=f"ch3_nav_{side}_cahv.txt"), text


def _distorted(model: CameraModel, kind: str) -> CameraModel:
    tilt = np.array([0.002, -0.0015, 0.001])
    o = model.unit_axis + tilt
    common = {"c": model.c, "a": model.a, "h": model.h, "v": model.v, "o": o / np.linalg.norm(o)}
    if kind == "cahvor":
        return CAHVOR(**common, r=(0.0, -0.06, 0.015), image_size=model.image_size)
    return CAHVORE(
        **common,
        r=(0.0, -0.04, 0.01),
        e=(2e-4, 5e-4, 0.0),
        model_type=3,
        linearity=0.85,
        image_size=model.image_size,
    )


def make_rig(kind: str = "isro", size: tuple[int, int] = _NATIVE_SIZE) -> SynthRig:
    """The rig of `kind` for images of `size` (width, height)."""
    if kind not in RIG_KINDS:
        raise ValueError(f"unknown rig {kind!r}; choose one of {', '.join(RIG_KINDS)}")
    width, height = size
    if width <= 0 or height <= 0 or width * height > 4096 * 4096:
        raise ValueError(f"image size {width}x{height} is out of range (1 to 4096 x 4096)")
    models, texts = {}, {}
    for side in ("left", "right"):
        model, text = _isro(side)
        if kind != "isro":
            model = _distorted(model, kind)
        if (width, height) != _NATIVE_SIZE:
            model = model.scaled(
                (width / _NATIVE_SIZE[0], height / _NATIVE_SIZE[1]), image_size=(width, height)
            )
        models[side] = model
        unchanged = kind == "isro" and (width, height) == _NATIVE_SIZE
        texts[f"ch3_nav_{side}_{'cahv' if kind == 'isro' else kind}.txt"] = (
            text if unchanged else format_model(model, units="mm")
        )
    return SynthRig(models["left"], models["right"], texts)
