"""Depth Anything V2 (a DINOv2 ViT with a DPT head), relative or metric, served by onnxruntime on
the CPU from the ONNX file that `python -m roverpipeline.training.export_depth_anything` makes of a weights
folder (torch and transformers are needed there only, once).

The file holds the network at one input size, chosen at export for a frame size, and the
preprocessing's constants in its metadata. Every image is resized to that input, so a frame of
another aspect than the export's is squashed, as the project's monocular network squashes to
its square (mono_net.py), and the map is resized back to the image. The preprocessing follows
the DA-V2 reference (`depth_anything_v2/dpt.py`, `image2tensor`) with numpy and OpenCV, as the
Hugging Face image processor would need torchvision and Pillow: RGB in [0, 1] by the dtype's
maximum, bicubic resize, normalisation by the metadata's mean and std.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from rovervision.onnx_session import file_sha256, open_model

MODEL_KIND = "depth-anything"  # the metadata's rover_vision.model
EXPORT_COMMAND = "python -m roverpipeline.training.export_depth_anything"


def onnx_file(path: Path | str) -> Path:
    """`path` as a model file; a weights folder is a one-line error saying how to convert it."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(
            f"{path} is a folder: Depth Anything runs from an ONNX file; convert the weights "
            f"once with {EXPORT_COMMAND} --weights {path} --out FILE.onnx"
        )
    return path


class DepthAnything:
    """An exported Depth Anything V2 model (relative or metric) on the CPU.

    `predict` returns, at the input image's size:
    - relative model (`metric` False): relative inverse depth, larger = nearer, known only up to
      an unknown scale and shift (affine-invariant disparity), as DA-V2 outputs it;
    - metric model (`metric` True): depth in metres, the pinhole z-depth along the optical axis
      (not range along the ray), in (0, `max_depth`].
    """

    def __init__(self, path: Path | str, threads: int = 1) -> None:
        """Open the ONNX file `path` to run on `threads` onnxruntime threads."""
        self.path = onnx_file(path)
        self.session, meta = open_model(
            self.path,
            threads,
            MODEL_KIND,
            "Depth Anything ONNX model",
            f"; make one with {EXPORT_COMMAND}",
        )
        try:
            self.input_shape = (int(meta["input_height"]), int(meta["input_width"]))
            self.mean = np.asarray(json.loads(meta["image_mean"]), np.float32).reshape(3)
            self.std = np.asarray(json.loads(meta["image_std"]), np.float32).reshape(3)
            self.metric = meta["depth_estimation_type"] == "metric"
            self.max_depth = float(meta["max_depth"]) if self.metric else None
        except (KeyError, ValueError) as err:
            raise ValueError(
                f"{self.path}: its Depth Anything metadata is incomplete ({err})"
            ) from None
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
        """A float32 (H, W) map for a grey (H, W) or BGR (H, W, 3) uint8/uint16 image: relative
        inverse depth or metric z-depth in metres (see the class docstring)."""
        out = self.session.run(None, {self.input_name: self.preprocess(image)})[0][0]
        height, width = image.shape[:2]
        depth = cv2.resize(out, (width, height), interpolation=cv2.INTER_LINEAR)
        return depth.astype(np.float32, copy=False)

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """(1, 3, h, w) float32 network input: RGB in [0, 1], resized, normalised."""
        if image.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"Depth Anything needs a uint8 or uint16 image, got {image.dtype}")
        if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise ValueError(f"Depth Anything needs a grey or BGR image, got shape {image.shape}")
        scaled = image.astype(np.float32) / np.float32(np.iinfo(image.dtype).max)
        height, width = self.input_shape
        # resize before making 3 channels: a third of the work for a grey image
        resized = cv2.resize(scaled, (width, height), interpolation=cv2.INTER_CUBIC)
        if resized.ndim == 2:
            rgb = np.repeat(resized[:, :, None], 3, axis=2)
        else:
            rgb = cv2.cvtColor(resized, cv2.COLOR_BGR2RGB)
        normalised = (rgb - self.mean) / self.std
        return np.ascontiguousarray(normalised.transpose(2, 0, 1)[None], dtype=np.float32)
