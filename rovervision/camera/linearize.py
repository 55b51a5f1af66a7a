"""Epipolar rectification: a pair of any CAHV-family models to two aligned CAHV models.

A single model linearizes to the CAHV model of the same camera (as VisionWorkbench's
linearize_camera). A pair linearizes to two CAHV models that share A, H and V and differ
only in C, with the baseline along the image rows, so a scene point lands on the same row
in both images (what SGBM and epipolar checks need). Remap grids resample the images.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rovervision.camera.models import CAHV, CameraModel, CameraModelError

# Edge rays wider than this from the axis are clipped (as VisionWorkbench's linearizer).
_WIDEST_EDGE_ANGLE = 3 * np.pi / 4


@dataclass(frozen=True)
class LinearizedCamera:
    """A CAHV model and, per pixel of its image, the (x, y) to sample in the original image."""

    model: CAHV
    source_map: np.ndarray  # (height, width, 2) float32; -1 where the original has no pixel

    def resample(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR) -> np.ndarray:
        """The original image resampled to `model` (0 outside the original)."""
        return cv2.remap(image, self.source_map, None, interpolation, borderValue=0)


@dataclass(frozen=True)
class EpipolarPair:
    """Two linearized cameras sharing A, H and V: a scene point lands on one row in both."""

    left: LinearizedCamera
    right: LinearizedCamera

    def resample(
        self, left_image: np.ndarray, right_image: np.ndarray, interpolation: int = cv2.INTER_LINEAR
    ) -> tuple[np.ndarray, np.ndarray]:
        """Both images resampled to the aligned models."""
        return self.left.resample(left_image, interpolation), self.right.resample(
            right_image, interpolation
        )


def _unit(vec: np.ndarray) -> np.ndarray:
    return vec / np.linalg.norm(vec)


def _source_map(aligned: CAHV, original: CameraModel, range_m: float) -> np.ndarray:
    width, height = aligned.image_size
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    origins, directions = aligned.unproject(np.stack([xs.ravel(), ys.ravel()], axis=1))
    source = original.project(origins + range_m * directions)
    return np.nan_to_num(source, nan=-1.0).reshape(height, width, 2).astype(np.float32)


def _input_size(model: CameraModel) -> tuple[int, int]:
    if model.image_size is None:
        raise CameraModelError("linearizing needs the model's image_size: this model has none")
    return model.image_size


def _fov_scales(
    model: CameraModel,
    axis: np.ndarray,
    right: np.ndarray,
    down: np.ndarray,
    out_size: tuple[int, int],
) -> np.ndarray:
    """Horizontal and vertical scales (pixels) that put the original's nearest edge at the output's edge.

    Edge rays are measured at the corners and mid-edges of the original image, so the
    output holds (nearly: strong distortion bows the edges in between) only pixels the
    original saw, as VisionWorkbench's "minfov".
    """
    w, h = _input_size(model)
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    sides = {
        0: (np.array([[0, 0], [0, cy], [0, h - 1], [w - 1, 0], [w - 1, cy], [w - 1, h - 1]]), down),
        1: (
            np.array([[0, 0], [cx, 0], [w - 1, 0], [0, h - 1], [cx, h - 1], [w - 1, h - 1]]),
            right,
        ),
    }
    scales = np.empty(2)
    for index, (pixels, across) in sides.items():
        _, rays = model.unproject(pixels.astype(np.float64))
        in_plane = rays - (rays @ across)[:, None] * across
        cosines = (in_plane / np.linalg.norm(in_plane, axis=1)[:, None]) @ axis
        cos = max(float(cosines.max()), float(np.cos(_WIDEST_EDGE_ANGLE)))
        scales[index] = (out_size[index] / 2.0) * cos / np.sqrt(1.0 - cos * cos)
    return scales


def _aligned_cahv(c, axis, right, down, scales, size) -> CAHV:
    hc, vc = (size[0] - 1) / 2.0, (size[1] - 1) / 2.0
    return CAHV(
        c=c,
        a=axis,
        h=scales[0] * right + hc * axis,
        v=scales[1] * down + vc * axis,
        image_size=size,
    )


def linearize_model(
    model: CameraModel, *, image_size: tuple[int, int] | None = None, range_m: float = 10.0
) -> LinearizedCamera:
    """A CAHV model of the same camera, looking along the ray of the original image's centre.

    The output (image_size, default the original's) shows only what the original saw;
    its principal point is the image centre. range_m is where the grid samples the rays
    of non-central (CAHVORE) models.
    """
    size = _input_size(model)
    out_size = image_size or size
    _, centre_ray = model.unproject(np.array([[(size[0] - 1) / 2.0, (size[1] - 1) / 2.0]]))
    axis = centre_ray[0]
    down = _unit(np.cross(model.unit_axis, model.h_prime))
    right = _unit(np.cross(down, axis))
    down = _unit(np.cross(axis, right))
    aligned = _aligned_cahv(
        model.center, axis, right, down, _fov_scales(model, axis, right, down, out_size), out_size
    )
    return LinearizedCamera(aligned, _source_map(aligned, model, range_m))


def linearize_pair(
    left: CameraModel,
    right: CameraModel,
    *,
    image_size: tuple[int, int] | None = None,
    range_m: float = 10.0,
    margin: float = 0.0,
) -> EpipolarPair:
    """Epipolar-aligned CAHV models for a stereo pair, with the grids to resample to them.

    Both look along the mean of the two axes made perpendicular to the baseline, with
    rows along the baseline; the scale is the larger of the two cameras' (so neither
    output shows anything its original did not see). image_size defaults to the left's.
    `margin` widens both outputs by that share of their size on every side at the same
    scale, so that they hold the originals' edges too (where the two cameras are turned
    apart, the edges of one lie outside the other's aligned view); what no original pixel
    covers resamples to black.
    """
    out_size = image_size or _input_size(left)
    baseline = right.center - left.center
    if np.linalg.norm(baseline) < 1e-9:
        raise CameraModelError("the two cameras share a centre: no baseline to rectify along")
    x_axis = _unit(baseline)
    if x_axis @ (left.h_prime + right.h_prime) < 0:
        x_axis = -x_axis
    mean_axis = _unit(left.unit_axis + right.unit_axis)
    z_axis = _unit(mean_axis - (mean_axis @ x_axis) * x_axis)
    y_axis = np.cross(z_axis, x_axis)
    if y_axis @ (left.v_prime + right.v_prime) < 0:
        y_axis = -y_axis
    scales = np.maximum(
        _fov_scales(left, z_axis, x_axis, y_axis, out_size),
        _fov_scales(right, z_axis, x_axis, y_axis, out_size),
    )
    pad = (round(margin * out_size[0]), round(margin * out_size[1]))
    wide = (out_size[0] + 2 * pad[0], out_size[1] + 2 * pad[1])
    aligned = [
        _aligned_cahv(m.center, z_axis, x_axis, y_axis, scales, out_size).shifted(
            -pad[0], -pad[1], image_size=wide
        )
        for m in (left, right)
    ]
    return EpipolarPair(
        LinearizedCamera(aligned[0], _source_map(aligned[0], left, range_m)),
        LinearizedCamera(aligned[1], _source_map(aligned[1], right, range_m)),
    )
