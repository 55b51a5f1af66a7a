"""The distance network as a triangulation method: (x1, y1, x2, y2) -> (X, Y, Z) by an ONNX
model served by onnxruntime (trained by training/train_ann.py).

The model's metadata names its rig and the range of distances it was trained on. Points
it puts outside that range are returned as they are and flagged, never capped: the
network has not learned there, and the caller decides (the objects table says so).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rovervision.onnx_session import file_sha256, open_session

NETWORK_METHOD = "network"


@dataclass
class DistanceNetwork:
    """A loaded distance network; `points` follows rovervision.distances.PointMethod."""

    path: Path
    threads: int = 1
    name: str = field(init=False)
    model_sha256: str = field(init=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self.session = open_session(self.path, self.threads, "distance network")
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("rover_vision.model") != "distance-network":
            raise ValueError(f"{self.path}: not a rover-vision distance network")
        self.variant = meta["variant"]
        self.rig_id = meta["rig_id"]
        self.range_m = (float(meta["range_min_m"]), float(meta["range_max_m"]))
        self.name = NETWORK_METHOD
        self.model_sha256 = file_sha256(self.path)

    def predict(self, px_left: np.ndarray, px_right: np.ndarray) -> np.ndarray:
        """(N, 3) points, rig frame, metres."""
        pixels = np.hstack([px_left, px_right]).astype(np.float32).reshape(-1, 4)
        if len(pixels) == 0:
            return np.zeros((0, 3))
        return self.session.run(None, {"pixels": pixels})[0].astype(np.float64)

    def beyond_training(self, points: np.ndarray, origin: np.ndarray) -> np.ndarray:
        """Which points lie outside the distances the network was trained on."""
        ranges = np.linalg.norm(points - origin, axis=1)
        return (ranges < self.range_m[0]) | (ranges > self.range_m[1])

    def points(self, px_left: np.ndarray, px_right: np.ndarray) -> tuple[np.ndarray, None]:
        return self.predict(px_left, px_right), None


NETWORK_PREFERENCE = ("distance-physics", "distance-paper")  # the more accurate first


def shipped_network(rig_id: str | None) -> DistanceNetwork | None:
    """The shipped distance network trained for `rig_id` (physics-informed preferred)."""
    from rovervision.shipped import models_dir

    for name in NETWORK_PREFERENCE:
        path = models_dir() / f"{name}.onnx"
        if rig_id is not None and path.is_file():
            network = DistanceNetwork(path)
            if network.rig_id == rig_id:
                return network
    return None
