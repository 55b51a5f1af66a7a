"""Epipolar rectification: a pair of any CAHV-family models to two aligned CAHV models.

A single model linearizes to the CAHV model of the same camera (as VisionWorkbench's
linearize_camera). A pair linearizes to two CAHV models that share A, H and V and differ
only in C, with the baseline along the image rows, so a scene point lands on the same row
in both images (what SGBM and epipolar checks need). Remap grids resample the images.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from rovervision.camera.models import CAHV, CameraModel, CameraModelError

# Edge rays wider than this from the axis are clipped (as VisionWorkbench's linearizer).
_WIDEST_EDGE_ANGLE = 3 * np.pi / 4
# A pair's aligned window reaches at most this far from its axis: a planar view stretches
# without bound towards 90 degrees, and no NavCam frame is that wide.
_WIDEST_PAIR_ANGLE = np.radians(70.0)
_GRID_STEP = 4  # a non-linear model's resampling map is solved on every 4th pixel


@dataclass(frozen=True)
class LinearizedCamera:
    """A CAHV model and, per pixel of its image, the (x, y) to sample in the original image."""

    model: CAHV
    source_map: np.ndarray  # (height, width, 2) float32; -1 where the original has no pixel

    def resample(
        self,
        image: np.ndarray,
        interpolation: int = cv2.INTER_LINEAR,
        rows: slice = slice(None),
    ) -> np.ndarray:
        """The original image resampled to `model`'s `rows` (0 outside the original)."""
        return cv2.remap(image, self.source_map[rows], None, interpolation, borderValue=0)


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

    def points(self, pixels: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        """The points (N, 3) that left pixels (N, 2) see at their disparities (N,), NaN or
        behind the cameras where a disparity is not positive.

        The two models share A, H and V and their centres differ along H' alone, so the rays
        of a left pixel and of the right pixel one disparity to its left meet where the depth
        along A is the focal length times that offset over the disparity: the point in
        closed form, with neither pixel unprojected."""
        left, right = self.left.model, self.right.model
        offset = float(left.h_prime @ (right.center - left.center))
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = left.hs * offset / disparity
        across = (pixels[:, 0] - left.hc) / left.hs
        down = (pixels[:, 1] - left.vc) / left.vs
        along = left.unit_axis + across[:, None] * left.h_prime + down[:, None] * left.v_prime
        return left.center + depth[:, None] * along


def _unit(vec: np.ndarray) -> np.ndarray:
    return vec / np.linalg.norm(vec)


def _project_pixels(aligned: CAHV, original: CameraModel, xs, ys, range_m: float) -> np.ndarray:
    """Where `original` sees the points `range_m` along the aligned pixels' rays (N, 2)."""
    pixels = np.stack([np.ravel(xs), np.ravel(ys)], axis=1).astype(np.float64)
    origins, directions = aligned.unproject(pixels)
    return original.project(origins + range_m * directions)


def _coarse_grid(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Every `_GRID_STEP`-th pixel's x and y, the grid reaching past the last row and column."""
    step = _GRID_STEP
    cols, rows = -(-(width - 1) // step) + 1, -(-(height - 1) // step) + 1
    return np.meshgrid(np.arange(cols) * step, np.arange(rows) * step)


def _fine_positions(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's place on the coarse grid, remap's maps: quarters of a cell, which remap's
    table of 1/32 steps holds exactly."""
    return np.meshgrid(
        np.arange(width, dtype=np.float32) / _GRID_STEP,
        np.arange(height, dtype=np.float32) / _GRID_STEP,
    )


def pixel_rays(model: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Each pixel's ray, row-major: origins and unit directions, (height * width, 3) each.

    A non-linear model (CAHVOR, CAHVORE) unprojects by Newton iteration, so its rays are
    solved on every `_GRID_STEP`-th pixel and interpolated bilinearly between: they are smooth
    over the whole image, which (unlike an aligned view) has no edge of the field of view.
    """
    width, height = _input_size(model)
    if isinstance(model, CAHV):
        xs, ys = np.meshgrid(
            np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
        )
        return model.unproject(np.stack([xs.ravel(), ys.ravel()], axis=1))
    gx, gy = _coarse_grid(width, height)
    pixels = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float64)
    xs, ys = _fine_positions(width, height)
    rays = []
    for coarse in model.unproject(pixels):
        fine = cv2.remap(coarse.reshape(*gx.shape, 3), xs, ys, cv2.INTER_LINEAR)
        rays.append(fine.reshape(-1, 3))
    origins, directions = rays
    return origins, directions / np.linalg.norm(directions, axis=1, keepdims=True)


def _homography_map(aligned: CAHV, original: CAHV) -> np.ndarray:
    """`_source_map` of two linear models with one centre: every point of an aligned pixel's
    ray lands on one original pixel, so the map is the homography from the aligned image to
    the original, (original's M) (aligned's M)^-1 with M the rows H, V, A; -1 where the ray
    lies behind the original."""
    if not np.allclose(aligned.center, original.center, rtol=0.0, atol=1e-9):
        raise CameraModelError("a homography maps only between models of one centre")
    width, height = aligned.image_size
    homography = original.projection_matrix()[:, :3] @ np.linalg.inv(
        aligned.projection_matrix()[:, :3]
    )
    xs = np.arange(width, dtype=np.float64)[None, :]
    ys = np.arange(height, dtype=np.float64)[:, None]
    u, v, w = (row[0] * xs + row[1] * ys + row[2] for row in homography)
    source = np.full((height, width, 2), -1.0, np.float32)
    front = w > 0
    source[..., 0][front] = (u / np.where(front, w, 1.0))[front]
    source[..., 1][front] = (v / np.where(front, w, 1.0))[front]
    return source


def _source_map(aligned: CAHV, original: CameraModel, range_m: float) -> np.ndarray:
    """Per aligned pixel, the original pixel to sample (-1 where it sees none); the aligned
    model has the original's centre (`linearize_model`, `linearize_pair`).

    A linear original (CAHV) is then a homography of the aligned image, whatever the range.
    A non-linear one (CAHVOR, CAHVORE) projects by Newton iteration, and a CAHVORE's rays
    leave a moving pupil, so its map is solved exactly, at `range_m`, on every
    `_GRID_STEP`-th pixel and interpolated bilinearly between (the map is smooth: on a Mars
    2020 NavCam tile its error is a few thousandths of a pixel at most); a pixel beside one
    the original does not see is solved exactly, so the edge of the field of view stays sharp.
    """
    if isinstance(original, CAHV):
        return _homography_map(aligned, original)
    width, height = aligned.image_size
    gx, gy = _coarse_grid(width, height)
    coarse = _project_pixels(aligned, original, gx, gy, range_m).reshape(*gx.shape, 2)
    seen = np.isfinite(coarse).all(axis=2)
    xs, ys = _fine_positions(width, height)
    fine = cv2.remap(np.nan_to_num(coarse).astype(np.float32), xs, ys, cv2.INTER_LINEAR)
    whole = cv2.remap(seen.astype(np.float32), xs, ys, cv2.INTER_LINEAR) > 1.0 - 1e-6
    exact = ~whole
    if exact.any():
        at_y, at_x = np.nonzero(exact)
        fine[at_y, at_x] = _project_pixels(aligned, original, at_x, at_y, range_m)
    return np.nan_to_num(fine, nan=-1.0).astype(np.float32)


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


def _centre_ray(model: CameraModel) -> np.ndarray:
    """The ray of the image's centre pixel: where the image looks, wherever its model's
    optical axis lies (a quadrant tile of a larger sensor has it near a corner)."""
    width, height = _input_size(model)
    _, ray = model.unproject(np.array([[(width - 1) / 2.0, (height - 1) / 2.0]]))
    return ray[0]


def _border_pixels(model: CameraModel, per_edge: int = 64) -> np.ndarray:
    """Pixels along the image's four edges, corners included."""
    width, height = _input_size(model)
    xs = np.linspace(0.0, width - 1.0, per_edge)
    ys = np.linspace(0.0, height - 1.0, per_edge)
    return np.concatenate(
        [
            np.column_stack([xs, np.zeros_like(xs)]),
            np.column_stack([xs, np.full_like(xs, height - 1.0)]),
            np.column_stack([np.zeros_like(ys), ys]),
            np.column_stack([np.full_like(ys, width - 1.0), ys]),
        ]
    )


def _window(
    models: tuple[CameraModel, ...], frame: np.ndarray, focal: np.ndarray
) -> tuple[float, float, float, float]:
    """The (left, top, right, bottom) aligned-image coordinates, relative to the principal
    point, that hold every border ray of `models` (rays wider than _WIDEST_PAIR_ANGLE from the
    axis are taken at that angle)."""
    limit = np.tan(_WIDEST_PAIR_ANGLE)
    tangents = []
    for model in models:
        _, rays = model.unproject(_border_pixels(model))
        local = rays @ frame.T  # (x, y, z) in the aligned frame
        forward = np.maximum(local[:, 2], 1e-9)
        tangents.append(np.clip(local[:, :2] / forward[:, None], -limit, limit))
    uv = np.concatenate(tangents) * focal
    return (
        float(uv[:, 0].min()),
        float(uv[:, 1].min()),
        float(uv[:, 0].max()),
        float(uv[:, 1].max()),
    )


def linearize_pair(
    left: CameraModel,
    right: CameraModel,
    *,
    scale: float = 1.0,
    range_m: float = 10.0,
    margin: float = 0.0,
) -> EpipolarPair:
    """Epipolar-aligned CAHV models for a stereo pair, with the grids to resample to them.

    Both look along the mean of the two images' centre rays made perpendicular to the
    baseline, with rows along the baseline, at the originals' mean focal length times
    `scale`. Their common window holds every pixel of both originals, wherever the optical
    axis lies in them (a subframe or a quadrant tile has it off centre or outside): a point
    either camera saw is in both aligned views, and what no original pixel covers resamples
    to black. `margin` widens the window by that share of its size on every side.
    """
    if scale <= 0:
        raise CameraModelError(f"the aligned views' scale must be positive, not {scale}")
    _input_size(left), _input_size(right)
    baseline = right.center - left.center
    if np.linalg.norm(baseline) < 1e-9:
        raise CameraModelError("the two cameras share a centre: no baseline to rectify along")
    x_axis = _unit(baseline)
    if x_axis @ (left.h_prime + right.h_prime) < 0:
        x_axis = -x_axis
    mean_axis = _unit(_centre_ray(left) + _centre_ray(right))
    z_axis = _unit(mean_axis - (mean_axis @ x_axis) * x_axis)
    y_axis = np.cross(z_axis, x_axis)
    if y_axis @ (left.v_prime + right.v_prime) < 0:
        y_axis = -y_axis
    focal = scale * np.array([(left.hs + right.hs) / 2.0, (left.vs + right.vs) / 2.0])
    frame = np.stack([x_axis, y_axis, z_axis])
    x_min, y_min, x_max, y_max = _window((left, right), frame, focal)
    pad_x, pad_y = margin * (x_max - x_min), margin * (y_max - y_min)
    x_min, x_max, y_min, y_max = x_min - pad_x, x_max + pad_x, y_min - pad_y, y_max + pad_y
    hc, vc = -math.floor(x_min), -math.floor(y_min)  # whole pixels: rows stay on the grid
    size = (math.ceil(x_max + hc) + 1, math.ceil(y_max + vc) + 1)
    aligned = [
        CAHV(
            c=m.center,
            a=z_axis,
            h=focal[0] * x_axis + hc * z_axis,
            v=focal[1] * y_axis + vc * z_axis,
            image_size=size,
        )
        for m in (left, right)
    ]
    return EpipolarPair(
        LinearizedCamera(aligned[0], _source_map(aligned[0], left, range_m)),
        LinearizedCamera(aligned[1], _source_map(aligned[1], right, range_m)),
    )
