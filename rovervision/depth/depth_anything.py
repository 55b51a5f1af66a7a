"""Depth Anything V2 (a DINOv2 ViT with a DPT head) run from a local folder of weights.

The folder has the Hugging Face layout: `config.json`, `model.safetensors` (or shards named
`*.safetensors`) and, optionally, `preprocessor_config.json`. Nothing is ever downloaded.
transformers and torch are optional (`pip install -e '.[depth]'`) and imported only when a model
is opened, so the rest of rovervision imports without them.

The image preprocessing is done here with numpy and OpenCV instead of the Hugging Face image
processor, which in transformers 5 needs torchvision and Pillow. It follows the DA-V2 reference
(`depth_anything_v2/dpt.py`, `image2tensor`): RGB in [0, 1], bicubic resize, ImageNet normalisation.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rovervision.onnx_session import file_sha256

DEFAULT_INPUT_SIZE = 518  # what DA-V2 was trained and evaluated at (37 patches of 14)
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
INSTALL_HINT = "pip install -e '.[depth]' or scripts/bootstrap depth"


class DepthAnything:
    """A Depth Anything V2 model (relative or metric) on the CPU.

    `predict` returns, at the input image's size:
    - relative model (`metric` False): relative inverse depth, larger = nearer, known only up to
      an unknown scale and shift (affine-invariant disparity), as DA-V2 outputs it;
    - metric model (`metric` True): depth in metres, the pinhole z-depth along the optical axis
      (not range along the ray), in (0, `max_depth`].
    """

    def __init__(self, weights: Path, threads: int = 1, *, input_size: int | None = None) -> None:
        """Open the model in folder `weights` to run on `threads` torch threads.

        `input_size` (short side of the network input, pixels) overrides the preprocessor
        config's size; smaller is faster and coarser.
        """
        self.weights = Path(weights)
        self.threads = threads
        config = _read_config(self.weights)
        self._weight_files = _weight_files(self.weights)
        processor = _read_json(self.weights / "preprocessor_config.json") or {}
        self.patch_size = int(config.get("patch_size", 14))
        self.input_size = _patch_multiple(
            input_size or _processor_size(processor) or DEFAULT_INPUT_SIZE, self.patch_size
        )
        self.mean = np.asarray(processor.get("image_mean", IMAGENET_MEAN), np.float32)
        self.std = np.asarray(processor.get("image_std", IMAGENET_STD), np.float32)
        self._model = _load_model(self.weights)
        self._sha256: str | None = None

    @property
    def metric(self) -> bool:
        """Whether the model gives metric depth (metres) rather than relative inverse depth."""
        return self._model.config.depth_estimation_type == "metric"

    @property
    def max_depth(self) -> float | None:
        """The metric model's largest depth in metres (its sigmoid's scale); None if relative."""
        return float(self._model.config.max_depth) if self.metric else None

    @property
    def sha256(self) -> str:
        """The model's identity for artifact keys (`weights_sha256`)."""
        if self._sha256 is None:
            self._sha256 = weights_sha256(self.weights)
        return self._sha256

    def network_size(self, height: int, width: int) -> tuple[int, int]:
        """The (height, width) the network sees for an image of this size: the short side is
        `input_size`, the aspect kept, and both sides multiples of the patch size."""
        scale = self.input_size / min(height, width)
        return (
            _patch_multiple(height * scale, self.patch_size),
            _patch_multiple(width * scale, self.patch_size),
        )

    def predict(self, image: np.ndarray) -> np.ndarray:
        """A float32 (H, W) map for a grey (H, W) or BGR (H, W, 3) uint8/uint16 image: relative
        inverse depth or metric z-depth in metres (see the class docstring)."""
        import torch

        pixels = self._preprocess(image)
        torch.set_num_threads(self.threads)  # process-wide, as torch has it
        with torch.inference_mode():
            out = self._model(pixel_values=torch.from_numpy(pixels)).predicted_depth
        depth = out[0].float().numpy()
        height, width = image.shape[:2]
        depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_LINEAR)
        return depth.astype(np.float32, copy=False)

    def _preprocess(self, image: np.ndarray) -> np.ndarray:
        """(1, 3, h, w) float32 network input: RGB in [0, 1], resized, normalised."""
        if image.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"Depth Anything needs a uint8 or uint16 image, got {image.dtype}")
        if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise ValueError(f"Depth Anything needs a grey or BGR image, got shape {image.shape}")
        scaled = image.astype(np.float32) / np.float32(np.iinfo(image.dtype).max)
        # The DINOv2 backbone cuts the input into 14 x 14 patches and the head's output covers
        # only whole patches: sides that are not multiples of 14 would lose their last rows and
        # columns, and the map would no longer line up with the image.
        height, width = self.network_size(*image.shape[:2])
        # resize before making 3 channels: a third of the work for a grey image
        resized = cv2.resize(scaled, (width, height), interpolation=cv2.INTER_CUBIC)
        if resized.ndim == 2:
            rgb = np.repeat(resized[:, :, None], 3, axis=2)
        else:
            rgb = cv2.cvtColor(resized, cv2.COLOR_BGR2RGB)
        normalised = (rgb - self.mean) / self.std
        return np.ascontiguousarray(normalised.transpose(2, 0, 1)[None], dtype=np.float32)


def _read_json(path: Path) -> dict[str, Any] | None:
    """A JSON object from `path`, None if there is no such file; a bad file is a one-line error."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not readable JSON: {err}") from None
    if isinstance(data, dict):
        return data
    raise ValueError(f"{path}: not a JSON object")


def _read_config(folder: Path) -> dict[str, Any]:
    if not folder.is_dir():
        raise FileNotFoundError(f"Depth Anything weights folder {folder} does not exist")
    config = _read_json(folder / "config.json")
    if config is None:
        raise FileNotFoundError(f"Depth Anything weights folder {folder} has no config.json")
    if config.get("model_type") != "depth_anything":
        raise ValueError(
            f"{folder}: config.json is not a Depth Anything model "
            f"(model_type {config.get('model_type')!r}, expected 'depth_anything')"
        )
    return config


def _weight_files(folder: Path) -> list[Path]:
    """model.safetensors, or every `*.safetensors` shard sorted by name."""
    single = folder / "model.safetensors"
    if single.is_file():
        return [single]
    shards = sorted(folder.glob("*.safetensors"))
    if not shards:
        raise FileNotFoundError(f"Depth Anything weights folder {folder} has no model.safetensors")
    return shards


def _processor_size(processor: dict[str, Any]) -> int | None:
    """The short side the preprocessor config asks for: {"height", "width"},
    {"shortest_edge"} or a plain number."""
    size = processor.get("size")
    if isinstance(size, (int, float)):
        return int(size)
    if isinstance(size, dict):
        if "shortest_edge" in size:
            return int(size["shortest_edge"])
        if "height" in size and "width" in size:
            return int(min(size["height"], size["width"]))
    return None


def _patch_multiple(value: float, patch: int) -> int:
    """The nearest multiple of `patch` to `value`, at least one patch."""
    return max(patch, round(value / patch) * patch)


def weights_sha256(folder: Path | str) -> str:
    """The identity of a weights folder without loading it: sha256 of model.safetensors; for
    a sharded model, sha256 over each shard's name and sha256, shards sorted by name."""
    files = _weight_files(Path(folder))
    if len(files) == 1:
        return file_sha256(files[0])
    digest = hashlib.sha256()
    for path in files:
        digest.update(f"{path.name}\0{file_sha256(path)}\n".encode())
    return digest.hexdigest()


@contextmanager
def _offline() -> Iterator[None]:
    """HF_HUB_OFFLINE=1 while transformers is imported and the model loaded."""
    before = os.environ.get("HF_HUB_OFFLINE")
    os.environ["HF_HUB_OFFLINE"] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("HF_HUB_OFFLINE", None)
        else:
            os.environ["HF_HUB_OFFLINE"] = before


def _load_model(folder: Path) -> Any:
    with _offline():
        try:
            import torch
            from transformers import DepthAnythingForDepthEstimation
            from transformers.utils import logging as hf_logging
        except ImportError as err:
            raise ImportError(
                f"{folder}: Depth Anything needs transformers and torch ({INSTALL_HINT}): {err}"
            ) from None
        bars = hf_logging.is_progress_bar_enabled()
        hf_logging.disable_progress_bar()  # no "Loading weights" bar on stderr per model
        try:
            model = DepthAnythingForDepthEstimation.from_pretrained(
                folder, local_files_only=True, use_safetensors=True, dtype=torch.float32
            )
        except Exception as err:  # noqa: BLE001 - transformers raises many kinds; one line each
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise ValueError(f"{folder}: transformers cannot load it: {first}") from None
        finally:
            if bars:
                hf_logging.enable_progress_bar()
    return model.eval()
