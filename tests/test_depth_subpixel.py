"""Sub-pixel disparity on a rendered plane: no pixel locking, a flat ground flat in range, and
each disparity's own error where the texture holds it."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from camera_fixtures import isro_rig

from rovervision.camera import StereoRig
from rovervision.depth.stereo import StereoConfig, StereoDepth
from rovervision.depth.subpixel import SubpixelConfig, refine

TEXEL_M = 0.004  # the plane's texture: smooth noise on a 4 mm grid, 12 m square
TEXELS = 3000


def _plane(rig: StereoRig) -> tuple[np.ndarray, float]:
    """A ground plane seen obliquely: normal and offset (n . x = offset), 5 m ahead of the
    left camera along its axis, tilted 60 degrees from facing it."""
    axis = rig.left.unit_axis
    down = rig.left.v_prime
    normal = -np.cos(np.radians(60)) * axis - np.sin(np.radians(60)) * down
    normal /= np.linalg.norm(normal)
    return normal, float(normal @ (rig.left.center + 5.0 * axis))


def _render(rig: StereoRig, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both cameras' 1024x1024 images of the textured plane, and the left's true ranges."""
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(
        rng.uniform(0, 255, (TEXELS, TEXELS)).astype(np.float32), (0, 0), 1.2
    )
    texture = cv2.normalize(texture, None, 20, 235, cv2.NORM_MINMAX)
    normal, offset = _plane(rig)
    e1 = np.cross(normal, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    origin = normal * offset
    images, truth = [], None
    for model in (rig.left, rig.right):
        width, height = model.image_size
        xs, ys = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
        origins, rays = model.unproject(np.column_stack([xs.ravel(), ys.ravel()]))
        t = (offset - origins @ normal) / (rays @ normal)
        hits = origins + t[:, None] * rays - origin
        u = (hits @ e1 / TEXEL_M + TEXELS / 2).reshape(height, width).astype(np.float32)
        v = (hits @ e2 / TEXEL_M + TEXELS / 2).reshape(height, width).astype(np.float32)
        images.append(cv2.remap(texture, u, v, cv2.INTER_CUBIC).astype(np.uint8))
        if truth is None:
            truth = np.where(t > 0, t, np.nan).reshape(height, width)
    return images[0], images[1], truth


@pytest.fixture(scope="module")
def plane():
    rig = StereoRig(*isro_rig())
    return rig, *_render(rig, seed=11)


def _locking(disparity: np.ndarray) -> float:
    """The largest bin of the disparities' fractional parts over the mean bin: 1 is uniform."""
    counts = np.histogram(disparity[np.isfinite(disparity)] % 1.0, 10, (0.0, 1.0))[0]
    return float(counts.max() / counts.mean())


def test_the_disparity_is_not_locked_to_whole_pixels(plane):
    rig, left, right, _ = plane
    depth = StereoDepth(rig)
    refined, sigma = depth.whole.disparity(left, right)
    sgbm_only = StereoDepth(rig, StereoConfig(subpixel=SubpixelConfig(iterations=0)))
    raw, _ = sgbm_only.whole.disparity(left, right)
    # measured: SGBM's parabola 4.37, the least-squares refinement 1.054
    assert _locking(raw) > 3.0
    assert _locking(refined) < 1.08
    assert np.isfinite(refined).mean() > 0.55  # measured 0.61
    assert np.nanmedian(sigma) < 0.02  # a sharp texture: measured 0.012 px


def test_a_flat_plane_is_flat_in_range(plane):
    rig, left, right, truth = plane
    found = StereoDepth(rig).range_map(left, right).range_m
    both = np.isfinite(found) & np.isfinite(truth) & (truth > 3.0) & (truth < 12.0)
    assert both.mean() > 0.6  # measured 0.646
    error = (found[both] - truth[both]) / truth[both]
    # measured: median 0.00000 and p95 0.0027 of range; SGBM's own parabola 0.0007 and 0.0073
    assert abs(np.median(error)) < 0.0003
    assert np.percentile(np.abs(error), 95) < 0.004


def test_a_window_without_texture_is_dropped():
    rng = np.random.default_rng(4)
    left = cv2.GaussianBlur(rng.uniform(0, 255, (120, 200)).astype(np.float32), (0, 0), 1.5)
    left[:, 100:] = 128.0
    right = np.roll(left, -6, axis=1)  # a disparity of 6 px everywhere
    # each camera's own sensor noise
    left, right = (image + rng.normal(0.0, 0.5, image.shape) for image in (left, right))
    start = np.full(left.shape, 6.3, np.float32)  # SGBM's guess, 0.3 px off
    refined, sigma = refine(left, right, start, SubpixelConfig())
    textured, band = refined[10:-10, 20:80], sigma[10:-10, 20:80]
    assert np.isfinite(textured).all()
    assert np.nanmax(np.abs(textured - 6.0)) < 0.1
    # the error band is the error's: within 3 sigma nearly everywhere (measured 0.999)
    assert np.mean(np.abs(textured - 6.0) <= 3.0 * band) > 0.95
    assert np.isfinite(refined[10:-10, 120:-20]).mean() < 0.05
