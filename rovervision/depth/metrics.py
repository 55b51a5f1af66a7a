"""Scores of a range map against a true one: AbsRel, RMSE, delta < 1.25 and completeness."""

from __future__ import annotations

import numpy as np

BANDS_M = ((1.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 30.0))
MAIN_BAND_M = (1.0, 10.0)


def depth_scores(predicted: np.ndarray, truth: np.ndarray, band_m: tuple[float, float]) -> dict:
    """Scores over the true pixels whose range lies in `band_m`; completeness is the share of
    them that got a range. Errors are over the pixels that did (NaN when none did)."""
    low, high = band_m
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(truth) & (truth >= low) & (truth < high)
    measured = inside & np.isfinite(predicted)
    p, t = predicted[measured].astype(np.float64), truth[measured].astype(np.float64)
    n_truth = int(inside.sum())
    if not len(t):
        nan = float("nan")
        return {
            "abs_rel": nan,
            "rmse_m": nan,
            "delta1": nan,
            "completeness": 0.0 if n_truth else nan,
            "n": 0,
            "n_truth": n_truth,
        }
    ratio = np.maximum(p / t, t / p)
    return {
        "abs_rel": float(np.mean(np.abs(p - t) / t)),
        "rmse_m": float(np.sqrt(np.mean((p - t) ** 2))),
        "delta1": float(np.mean(ratio < 1.25)),
        "completeness": float(len(t) / n_truth),
        "n": len(t),
        "n_truth": n_truth,
    }


def scale_shift_invariant(
    relative: np.ndarray, truth: np.ndarray, band_m: tuple[float, float]
) -> np.ndarray:
    """The relative inverse-depth map fitted to the truth by least squares in inverse depth
    (the best any alignment could do): how good the raw monocular map is, scale and shift aside."""
    low, high = band_m
    with np.errstate(invalid="ignore", divide="ignore"):
        inside = np.isfinite(truth) & (truth >= low) & (truth < high) & np.isfinite(relative)
        if inside.sum() < 2:
            return np.full(truth.shape, np.nan, np.float32)
        scale, shift = np.polyfit(relative[inside].astype(np.float64), 1.0 / truth[inside], 1)
        inverse = scale * relative.astype(np.float64) + shift
        return np.where(inverse > 0, 1.0 / inverse, np.nan).astype(np.float32)
