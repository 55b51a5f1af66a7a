"""A stereo rig: the two camera models of a pair, and the id that ties models to them."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from rovervision.camera.io import format_model
from rovervision.camera.models import CameraModel


@dataclass(frozen=True)
class StereoRig:
    """Left and right camera models in one frame, lengths in metres."""

    left: CameraModel
    right: CameraModel

    @property
    def baseline(self) -> float:
        """Distance between the camera centres, metres."""
        return float(np.linalg.norm(self.right.center - self.left.center))

    @property
    def rig_id(self) -> str:
        """sha256 of both models' parameters as written, in metres: the key a trained model
        is registered under, the same on every machine."""
        text = "".join(
            format_model(m, units="m", header=False, derived=False) for m in (self.left, self.right)
        )
        return hashlib.sha256(text.encode("ascii")).hexdigest()
