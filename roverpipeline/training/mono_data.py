"""The monocular depth network's training set, made from synthetic drops and their truth.

Every calibrated image of a drop (left and right: both have a truth frame) gives one example:

- the input: the image CLAHE-enhanced as the enhance stage does it (2.0, 8x8), resized to the
  network's square input with INTER_AREA (what `rovervision.depth.mono_net` does at inference);
- the target: inverse axial depth 1 / (range * cos(ray, camera axis)), metres^-1, per pixel of
  the image's own camera model (the drop's left or right model, by `_ncl_`/`_ncr_` in the
  product id), NaN where the truth range is NaN (sky); resized by area over the valid pixels
  only, NaN where less than half an output pixel saw the ground.

Splits are by drop: the drops of other seeds are other sites (sun, terrain, objects), so a
train/val/test split by seed is a split by site.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rovervision.camera import CameraModel, read_model
from rovervision.depth.align import axis_cosines
from rovervision.enhance import clahe

MIN_COVER = 0.5  # an output pixel needs this share of valid input pixels to get a target


@dataclass(frozen=True)
class MonoSet:
    """Examples of one split: images (N, S, S) uint8 (CLAHE, resized), targets (N, S, S)
    float32 inverse axial depth (NaN: no ground), the true range at network size (N, S, S)
    float32 (for scoring in range bands) and each example's product id."""

    images: np.ndarray
    inverse: np.ndarray
    ranges: np.ndarray
    product_ids: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.product_ids)

    @classmethod
    def concat(cls, sets: list[MonoSet]) -> MonoSet:
        return cls(
            np.concatenate([s.images for s in sets]),
            np.concatenate([s.inverse for s in sets]),
            np.concatenate([s.ranges for s in sets]),
            tuple(p for s in sets for p in s.product_ids),
        )


def drop_models(drop: Path) -> dict[str, CameraModel]:
    """The drop's left and right camera models (ISRO .txt files, millimetres)."""
    folder = Path(drop) / "nav" / "calibration"
    return {
        side: read_model(folder / f"ch3_nav_{side}_cahv.txt", units="mm")
        for side in ("left", "right")
    }


def side_of(product_id: str) -> str:
    """left or right, from the product id's camera code."""
    if "_ncl_" in product_id:
        return "left"
    if "_ncr_" in product_id:
        return "right"
    raise ValueError(f"{product_id}: neither a left (_ncl_) nor a right (_ncr_) NavCam product")


def inverse_axial_depth(ranges: np.ndarray, model: CameraModel) -> np.ndarray:
    """1 / (range * cos(ray, axis)) per pixel (H, W) float32; NaN where the range is NaN."""
    cos = axis_cosines(model)
    if cos.shape != ranges.shape:
        raise ValueError(f"range map {ranges.shape} does not fit the camera model {cos.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        return (1.0 / (ranges.astype(np.float64) * cos)).astype(np.float32)


def resize_valid(values: np.ndarray, size: int) -> np.ndarray:
    """Area resize of a map with NaN holes to (size, size): the mean of the valid input
    pixels under each output pixel, NaN where they cover less than MIN_COVER of it."""
    valid = np.isfinite(values)
    filled = np.where(valid, values, 0).astype(np.float32)
    total = cv2.resize(filled, (size, size), interpolation=cv2.INTER_AREA)
    cover = cv2.resize(valid.astype(np.float32), (size, size), interpolation=cv2.INTER_AREA)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = total / cover
    return np.where(cover >= MIN_COVER, out, np.nan).astype(np.float32)


def network_image(image: np.ndarray, size: int) -> np.ndarray:
    """A raw NavCam image as the network sees it in training: CLAHE, then INTER_AREA."""
    return cv2.resize(clahe(image), (size, size), interpolation=cv2.INTER_AREA)


def drop_examples(drop: Path, size: int) -> MonoSet:
    """Every calibrated image of a synthetic drop that has a truth frame, at `size`."""
    drop = Path(drop)
    models = drop_models(drop)
    frames = drop / "truth" / "frames"
    images, inverse, ranges, ids = [], [], [], []
    for png in sorted((drop / "nav" / "data" / "calibrated").rglob("*.png")):
        product = png.stem
        truth = frames / f"{product}.npz"
        if not truth.is_file():
            continue
        image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        if image is None or image.ndim != 2:
            raise ValueError(f"{png}: not a single-channel image")
        with np.load(truth, allow_pickle=False) as arrays:
            true_range = arrays["range"]
        images.append(network_image(image, size))
        inverse.append(
            resize_valid(inverse_axial_depth(true_range, models[side_of(product)]), size)
        )
        ranges.append(resize_valid(true_range, size))
        ids.append(product)
    if not ids:
        raise ValueError(f"{drop}: no calibrated image with a truth frame")
    return MonoSet(np.stack(images), np.stack(inverse), np.stack(ranges), tuple(ids))


def drop_folder(root: Path, seed: int, sites: int, frames: int) -> Path:
    return Path(root) / f"seed{seed}-{sites}x{frames}"


def render_drop(root: Path, seed: int, sites: int, frames: int) -> tuple[Path, float]:
    """The 512x512 drop of `seed` in root/seed<N>-<sites>x<frames>, rendered unless it is
    there already; and the seconds rendering took (0 for one found)."""
    from roverpipeline.synth.generate import SynthOptions, generate

    out = drop_folder(root, seed, sites, frames)
    if (out / "truth" / "options.json").is_file():
        return out, 0.0
    start = time.perf_counter()
    generate(out, SynthOptions(sites=sites, frames=frames, seed=seed, size=(512, 512)))
    return out, time.perf_counter() - start


def describe(drops: dict[str, tuple[list[int], int]], sets: dict[str, MonoSet], frames: int) -> str:
    """One line naming the drops of each split (for the model's metadata and card)."""
    parts = [
        f"{name} seeds {' '.join(map(str, seeds))} x {sites} sites ({len(sets[name])} images)"
        for name, (seeds, sites) in drops.items()
    ]
    return (
        f"synthetic 512x512 drops (synth.generate, isro rig, {frames} pairs per site, left and "
        f"right images, CLAHE 2.0 8x8): " + "; ".join(parts)
    )
