"""Sub-pixel disparity by local least squares, and each disparity's own error.

SGBM's sub-pixel step fits a parabola to three matching costs, which pulls the disparity
towards whole pixels ("pixel locking", Shimizu & Okutomi 2005): a flat patch of ground turns
into terraces, one per whole pixel of disparity, that a hazard map reads as steps. Here each
pixel's disparity is refined by Gauss-Newton on the intensity difference over a window
around it (Lucas & Kanade's alignment, along the row only), both windows' means removed so a
gain or offset between the cameras does not bias it. The same fit gives the disparity's
standard error, from the residual and the window's horizontal gradient energy: where the
window has no texture (a smooth sky, a blank dune face) that error is large, and the match
is dropped instead of trusted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

_DERIVATIVE = np.array([[-0.5, 0.0, 0.5]], np.float32)
# Immerkaer's noise operator: zero on any plane; iid noise of sigma comes out with sigma 6
_NOISE = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def noise_sigma(image: np.ndarray) -> float:
    """The image's noise, grey levels (one sigma), robustly from the median response of
    Immerkaer's operator over the non-black pixels (an aligned view's border is black)."""
    response = np.abs(cv2.filter2D(image.astype(np.float32), -1, _NOISE))[1:-1, 1:-1]
    lit = cv2.erode((image > 0).astype(np.uint8), np.ones((3, 3), np.uint8))[1:-1, 1:-1] > 0
    if not lit.any():
        return 0.0
    return float(np.median(response[lit]) * 1.4826 / 6.0)


@dataclass(frozen=True)
class SubpixelConfig:
    """The refinement (all enter the depth stage's key through StereoConfig)."""

    window_px: int = 9  # the least-squares window, matching px
    iterations: int = 4
    max_step_px: float = 0.5  # one update moves a disparity at most this far
    max_shift_px: float = 1.0  # a refined disparity this far from SGBM's is dropped
    # a window whose fit leaves the disparity surer than this is kept (one sigma, px)...
    max_sigma_px: float = 0.5
    # ...and whose left gradient energy is this many times what the image's noise alone
    # gives (pure noise fits with a band of about 2 / window_px px, a band that lies)
    min_texture: float = 4.0


def _window_sum(values: np.ndarray, side: int) -> np.ndarray:
    return cv2.boxFilter(values, cv2.CV_32F, (side, side), normalize=False)


def _window_mean(values: np.ndarray, side: int) -> np.ndarray:
    return cv2.boxFilter(values, cv2.CV_32F, (side, side), normalize=True)


def refine(
    left: np.ndarray, right: np.ndarray, disparity: np.ndarray, conf: SubpixelConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The refined disparity and its standard error (px), NaN where dropped.

    `left` and `right` are the aligned grey images, `disparity` SGBM's (NaN: unmatched), all
    on the aligned left image's pixels: left pixel x matches right pixel x - disparity.
    """
    side = conf.window_px
    lf = left.astype(np.float32)
    rf = right.astype(np.float32)
    gradient = cv2.filter2D(rf, -1, _DERIVATIVE, borderType=cv2.BORDER_REPLICATE)
    measured = np.isfinite(disparity)
    start = np.where(measured, disparity, 0.0).astype(np.float32)
    height, width = disparity.shape
    xs = np.broadcast_to(np.arange(width, dtype=np.float32), (height, width))
    ys = np.broadcast_to(np.arange(height, dtype=np.float32)[:, None], (height, width))
    lz = lf - _window_mean(lf, side)
    left_slope = cv2.filter2D(lf, -1, _DERIVATIVE, borderType=cv2.BORDER_REPLICATE)
    left_slope -= _window_mean(left_slope, side)
    # the central difference of iid noise of sigma n has variance n^2 / 2
    textured = _window_sum(left_slope * left_slope, side) >= (
        conf.min_texture * side * side * noise_sigma(left) ** 2 / 2.0
    )
    weight = measured.astype(np.float32)  # an unmatched neighbour says nothing of a window
    d = start.copy()
    for done in range(conf.iterations + 1):  # the last pass measures the fit, moves nothing
        at = xs - d
        warped = cv2.remap(rf, at, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        slope = cv2.remap(gradient, at, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        residual = lz - (warped - _window_mean(warped, side))
        slope -= _window_mean(slope, side)
        if done == conf.iterations:
            break
        # each window's pixels were sampled at their own disparities; to first order a
        # neighbour q sampled at the window's disparity D instead has the residual
        # e_q + G_q (D - d_q), so the window's least-squares D is one ratio of window sums
        energy = slope * slope * weight
        with np.errstate(divide="ignore", invalid="ignore"):
            best = _window_sum(energy * d - weight * slope * residual, side) / _window_sum(
                energy, side
            )
        step = np.clip(np.nan_to_num(best - d), -conf.max_step_px, conf.max_step_px)
        d += np.where(measured, step, 0.0).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        count = _window_sum(weight, side)
        variance = _window_sum(weight * residual * residual, side) / (count - 2)
        sigma = np.sqrt(variance / _window_sum(weight * slope * slope, side))
    keep = (
        measured
        & textured
        & (count >= side * side / 2)
        & (np.abs(d - start) <= conf.max_shift_px)
        & (sigma <= conf.max_sigma_px)
    )
    return np.where(keep, d, np.nan).astype(np.float32), np.where(keep, sigma, np.nan).astype(
        np.float32
    )
