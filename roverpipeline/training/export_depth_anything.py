"""Depth Anything V2 weights to an ONNX file, once, so the depth stage runs it through onnxruntime.

The weights folder has the Hugging Face layout: `config.json`, `model.safetensors` (or shards
named `*.safetensors`) and, optionally, `preprocessor_config.json`. It is read offline
(HF_HUB_OFFLINE=1): nothing is ever downloaded.

The graph is traced at one input size, since a dynamic-shape export keeps the traced shape inside
the graph and fails at another: the size DA-V2 would use for a frame of `--frame-size` (short
side `--input-size`, else the preprocessor config's, else 518; the aspect kept, both sides
multiples of the patch). The runner resizes every image to it. Before the file is written,
torch and onnxruntime run on one random input; a difference beyond `PARITY_TOLERANCE` writes
nothing.

    python -m roverpipeline.training.export_depth_anything --weights DIR --out FILE.onnx \
        [--frame-size 1024x1024] [--input-size N]

Needs transformers, torch and onnx; rovervision/depth/depth_anything.py runs the file.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import torch

from roverpipeline.training.onnx_export import export_onnx
from rovervision.depth.depth_anything import MODEL_KIND
from rovervision.onnx_session import file_sha256, open_session

DEFAULT_INPUT_SIZE = 518  # what DA-V2 was trained and evaluated at (37 patches of 14)
DEFAULT_FRAME_SIZE = (1024, 1024)  # (width, height): a NavCam frame
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
# the largest |onnxruntime - torch| allowed, as a share of the torch map's largest |value|, or
# of 1 if that is smaller: a near-zero map (a randomly initialised model's) would otherwise be
# held to float32 rounding
PARITY_TOLERANCE = 1e-4
NAMES = ("pixel_values", "predicted_depth")  # the graph's input and output
INSTALL_HINT = "pip install -e '.[depth]' or scripts/bootstrap depth"


@dataclass(frozen=True)
class Exported:
    """What an export wrote: the file, its sha256, the parity check and the metadata."""

    out: Path
    sha256: str
    max_diff: float
    allowed: float
    metadata: dict[str, str]


class _PredictedDepth(torch.nn.Module):
    """The model as a tensor-to-tensor function, as the exporter traces it."""

    def __init__(self, model: torch.nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        return self.model(pixel_values=pixel_values).predicted_depth


def export(
    weights: Path,
    out: Path,
    frame_size: tuple[int, int] = DEFAULT_FRAME_SIZE,
    input_size: int | None = None,
    tolerance: float = PARITY_TOLERANCE,
) -> Exported:
    """Write the model in folder `weights` to `out`, its input the network size for a frame of
    `frame_size` (width, height); refuse (ValueError, nothing written) if onnxruntime's map
    differs from torch's by more than `tolerance` of the map's largest value (see
    PARITY_TOLERANCE)."""
    weights, out = Path(weights), Path(out)
    model = load_model(weights)  # the folder, its config and its weight files checked first
    processor = _read_json(weights / "preprocessor_config.json") or {}
    patch = int(model.config.patch_size)
    short = _patch_multiple(input_size or _processor_size(processor) or DEFAULT_INPUT_SIZE, patch)
    height, width = network_size(frame_size[1], frame_size[0], short, patch)
    metadata = _metadata(model.config, processor, frame_size, short, (height, width))
    metadata["weights_sha256"] = weights_sha256(weights)
    out.parent.mkdir(parents=True, exist_ok=True)
    part = out.with_name(out.name + ".part")
    try:
        with warnings.catch_warnings():
            # traced at the one size it runs at, so the shapes the tracer warns of are right
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)  # the house's exporter, on purpose
            example = torch.zeros(1, 3, height, width)
            export_onnx(_PredictedDepth(model), example, part, NAMES, "batch", metadata)
        max_diff, allowed = _parity(model, part, (height, width), tolerance)
        if max_diff > allowed:
            raise ValueError(
                f"{weights}: onnxruntime's map differs from torch's by up to {max_diff:.3g} on a "
                f"random input, over the {allowed:.3g} allowed ({tolerance:g} of its largest "
                f"value, at least of 1); {out} not written"
            )
        os.replace(part, out)
    finally:
        part.unlink(missing_ok=True)
    return Exported(out, file_sha256(out), max_diff, allowed, metadata)


def _metadata(
    config: Any,
    processor: dict[str, Any],
    frame_size: tuple[int, int],
    short: int,
    shape: tuple[int, int],
) -> dict[str, str]:
    """What the runner needs to feed the file and read its map, and how it was made."""
    metric = config.depth_estimation_type == "metric"
    output = (
        "metric z-depth in metres, in (0, max_depth]"
        if metric
        else "relative inverse depth, larger = nearer, known up to a scale and shift"
    )
    metadata = {
        "rover_vision.model": MODEL_KIND,
        "depth_estimation_type": "metric" if metric else "relative",
        "input_height": str(shape[0]),
        "input_width": str(shape[1]),
        "patch_size": str(config.patch_size),
        "image_mean": json.dumps([float(v) for v in processor.get("image_mean", IMAGENET_MEAN)]),
        "image_std": json.dumps([float(v) for v in processor.get("image_std", IMAGENET_STD)]),
        "frame_size": f"{frame_size[0]}x{frame_size[1]}",
        "input_size": str(short),
        "made_by": (
            "python -m roverpipeline.training.export_depth_anything (training/onnx_export.py; "
            f"transformers {version('transformers')}, torch {torch.__version__})"
        ),
        "input": (
            f"{NAMES[0]} (batch, 3, H, W) float32: the image as RGB scaled to [0, 1] by its "
            "dtype's maximum, resized to W x H bicubic, less image_mean, over image_std"
        ),
        "output": f"{NAMES[1]} (batch, H, W) float32: {output}",
    }
    if metric:
        metadata["max_depth"] = str(float(config.max_depth))
    return metadata


def _parity(
    model: torch.nn.Module, path: Path, shape: tuple[int, int], tolerance: float
) -> tuple[float, float]:
    """The largest |onnxruntime - torch| on one random input, and the largest allowed."""
    generator = torch.Generator().manual_seed(0)
    pixels = torch.randn(1, 3, *shape, generator=generator).numpy()
    reference = torch_predict(model, pixels)
    session = open_session(path, 1, "exported Depth Anything model")
    found = session.run(None, {NAMES[0]: pixels})[0][0]
    scale = max(float(np.abs(reference).max()), 1.0)
    return float(np.abs(found - reference).max()), tolerance * scale


def torch_predict(model: torch.nn.Module, pixels: np.ndarray) -> np.ndarray:
    """The (h, w) map torch makes of a (1, 3, h, w) network input: the export's reference."""
    with torch.inference_mode():
        out = model(pixel_values=torch.from_numpy(pixels)).predicted_depth
    return out[0].float().numpy()


def network_size(height: int, width: int, short: int, patch: int) -> tuple[int, int]:
    """The (height, width) DA-V2 sees of a frame of this size: the short side `short`, the
    aspect kept, both sides multiples of `patch` (the head's map covers only whole patches)."""
    scale = short / min(height, width)
    return _patch_multiple(height * scale, patch), _patch_multiple(width * scale, patch)


def _patch_multiple(value: float, patch: int) -> int:
    """The nearest multiple of `patch` to `value`, at least one patch."""
    return max(patch, round(value / patch) * patch)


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


def _check_folder(folder: Path) -> None:
    """The one-line errors of a folder that cannot hold a DA-V2 model, before transformers."""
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
    _weight_files(folder)


def _weight_files(folder: Path) -> list[Path]:
    """model.safetensors, or every `*.safetensors` shard sorted by name."""
    single = folder / "model.safetensors"
    if single.is_file():
        return [single]
    shards = sorted(folder.glob("*.safetensors"))
    if not shards:
        raise FileNotFoundError(f"Depth Anything weights folder {folder} has no model.safetensors")
    return shards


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


def load_model(folder: Path) -> torch.nn.Module:
    """The model in `folder`, float32, in eval mode; its faults are one-line errors naming it."""
    folder = Path(folder)
    _check_folder(folder)
    with _offline():
        try:
            from transformers import DepthAnythingForDepthEstimation
            from transformers.utils import logging as hf_logging
        except ImportError as err:
            raise ImportError(
                f"{folder}: Depth Anything needs transformers ({INSTALL_HINT}): {err}"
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


def frame_size(text: str) -> tuple[int, int]:
    """(width, height) of a WIDTHxHEIGHT argument."""
    try:
        width, height = (int(side) for side in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give WIDTHxHEIGHT, e.g. 1024x1024") from None
    if width < 1 or height < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: both sides must be positive")
    return width, height


def main(argv: list[str] | None = None) -> Exported:
    parser = argparse.ArgumentParser(
        prog="python -m roverpipeline.training.export_depth_anything",
        description=__doc__.splitlines()[0],
    )
    parser.add_argument("--weights", type=Path, required=True, help="the DA-V2 weights folder")
    parser.add_argument("--out", type=Path, required=True, help="the ONNX file to write")
    parser.add_argument(
        "--frame-size",
        type=frame_size,
        default=DEFAULT_FRAME_SIZE,
        metavar="WIDTHxHEIGHT",
        help="the frames it will see, for the network's aspect (default 1024x1024)",
    )
    parser.add_argument(
        "--input-size",
        type=int,
        default=None,
        help="the network input's short side, pixels (default: the preprocessor's, else 518)",
    )
    args = parser.parse_args(argv)
    try:
        made = export(args.weights, args.out, args.frame_size, args.input_size)
    except (OSError, ValueError, ImportError) as err:
        raise SystemExit(f"error: {err}") from None
    meta = made.metadata
    kind = meta["depth_estimation_type"]
    if "max_depth" in meta:
        kind += f", max depth {meta['max_depth']} m"
    print(f"wrote {made.out} ({kind}; input {meta['input_width']}x{meta['input_height']})")
    print(f"sha256 {made.sha256} (weights {meta['weights_sha256']})")
    print(
        f"max |onnxruntime - torch| {made.max_diff:.3g} on a random input (allowed {made.allowed:.3g})"
    )
    return made


if __name__ == "__main__":
    main()
