"""Where the shipped models are: `models/` beside the package, or $ROVER_VISION_MODELS.

Onboard, or in a deployment that keeps its models elsewhere, the variable points at that
folder; a fresh clone finds the models it ships with no configuration.
"""

from __future__ import annotations

import os
from pathlib import Path

MODELS_ENV = "ROVER_VISION_MODELS"
DETECTOR = "detector-yolo11n-480.onnx"  # the float model: the nightly flow's
DETECTOR_FLIGHT = "detector-yolo11n-480-int8.onnx"  # its int8 build: the onboard default


def models_dir() -> Path:
    """The folder the shipped models are read from."""
    configured = os.environ.get(MODELS_ENV)
    return Path(configured) if configured else Path(__file__).resolve().parents[1] / "models"


def shipped_model(name: str) -> Path:
    """The path of a shipped model, with a clear error when it is not there."""
    path = models_dir() / name
    if not path.is_file():
        raise FileNotFoundError(
            f"model {name} is not in {models_dir()} (set {MODELS_ENV} to the folder holding it)"
        )
    return path
