"""Our monocular depth network (`models/depth-mono.onnx`, trained by training/train_mono.py),
served by onnxruntime on the CPU: a grey image to relative inverse depth.

The same role as Depth Anything's relative model: `predict` gives relative inverse depth
(larger = nearer, up to an unknown scale and shift) at the image's size, which
`rovervision.depth.align` makes metric per frame. The network was trained on CLAHE-enhanced
images; the depth stage passes the enhanced ones, so no enhancement is done here. The image is
scaled to [0, 1] by its dtype's maximum, resized to the model's fixed input with INTER_AREA,
and the map resized back bilinearly.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rovervision.onnx_session import file_sha256, open_model

MODEL_KIND = "mono-depth"  # the metadata's rover_vision.model
SHIPPED = "depth-mono.onnx"


def shipped_path() -> Path:
    """The shipped network's path (models/ or $ROVER_VISION_MODELS), a clear error if absent."""
    from rovervision.shipped import shipped_model

    return shipped_model(SHIPPED)


class MonoNet:
    """A loaded monocular depth network; `predict` follows DepthAnything's (relative)."""

    metric = False  # relative inverse depth, never metres

    def __init__(self, path: Path | str | None = None, threads: int = 1) -> None:
        self.path = Path(path) if path is not None else shipped_path()
        self.session, meta = open_model(
            self.path, threads, MODEL_KIND, "rover-vision monocular depth network"
        )
        try:
            self.input_size = int(meta["input_size"])
        except (KeyError, ValueError):
            raise ValueError(f"{self.path}: its metadata has no input_size") from None
        self.input_name = self.session.get_inputs()[0].name
        self.metadata = meta
        self._sha256: str | None = None

    @property
    def sha256(self) -> str:
        """The model's identity for artifact keys: the ONNX file's sha256."""
        if self._sha256 is None:
            self._sha256 = file_sha256(self.path)
        return self._sha256

    def predict(self, image: np.ndarray) -> np.ndarray:
        """Relative inverse depth (H, W) float32 of a grey (H, W) or BGR (H, W, 3) uint8 or
        uint16 image (enhanced already: CLAHE is not applied here)."""
        if image.dtype not in (np.uint8, np.uint16):
            raise ValueError(
                f"the monocular network needs a uint8 or uint16 image, got {image.dtype}"
            )
        if image.ndim == 3 and image.shape[2] == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        elif image.ndim != 2:
            raise ValueError(
                f"the monocular network needs a grey or BGR image, got shape {image.shape}"
            )
        height, width = image.shape
        scaled = image.astype(np.float32) / np.float32(np.iinfo(image.dtype).max)
        size = self.input_size
        if (height, width) != (size, size):
            scaled = cv2.resize(scaled, (size, size), interpolation=cv2.INTER_AREA)
        out = self.session.run(None, {self.input_name: scaled[None, None]})[0][0, 0]
        if (height, width) != (size, size):
            out = cv2.resize(out, (width, height), interpolation=cv2.INTER_LINEAR)
        return np.ascontiguousarray(out, dtype=np.float32)
