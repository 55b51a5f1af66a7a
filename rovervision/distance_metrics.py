"""Distance errors the way the paper reports them: the absolute difference of the distance
from the left camera centre, median and IQR, in a band of distances (1-10 m); and, per range
band, the floor that stereo itself puts under them."""

from __future__ import annotations

import numpy as np

from rovervision.camera import StereoRig

BAND_M = (1.0, 10.0)
# Bands of true range the figures are also given in: most keypoints are 1-2 m away, so the
# 1-10 m medians say little about the far field.
RANGE_BANDS_M = ((1.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0))
SIGMA_D_PX = 0.25  # the disparity error (pixels) the stereo limit is stated for


def ranges(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Distance of each point (N, 3) from `origin`, NaN where the point is unknown."""
    return np.linalg.norm(points - origin, axis=1)


def in_band(
    distance: np.ndarray, band: tuple[float, float], *, half_open: bool = False
) -> np.ndarray:
    """Where `distance` lies in `band`: both edges included (the paper's 1-10 m), or the upper
    one left out (`half_open`), so that adjacent bands share no point; NaN lies in none."""
    with np.errstate(invalid="ignore"):
        upper = distance < band[1] if half_open else distance <= band[1]
        return np.isfinite(distance) & (distance >= band[0]) & upper


def range_errors(predicted: np.ndarray, reference: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """|distance(predicted) - distance(reference)| in metres for every point, NaN where either
    is unknown: scored once, then picked by whatever band a figure is given in."""
    return np.abs(ranges(predicted, origin) - ranges(reference, origin))


def distance_errors(
    predicted: np.ndarray,
    reference: np.ndarray,
    origin: np.ndarray,
    band: tuple[float, float] = BAND_M,
) -> np.ndarray:
    """|distance(predicted) - distance(reference)| in metres, for reference points whose
    distance lies in `band` (NaN references are left out)."""
    errors = range_errors(predicted, reference, origin)
    return errors[in_band(ranges(reference, origin), band) & np.isfinite(errors)]


def summary_cm(errors_m: np.ndarray) -> dict[str, float | list[float] | int]:
    """Median and IQR in centimetres, and the count."""
    if errors_m.size == 0:
        return {"median_cm": float("nan"), "iqr_cm": [float("nan"), float("nan")], "n": 0}
    q25, median, q75 = np.percentile(errors_m * 100, [25, 50, 75])
    return {"median_cm": float(median), "iqr_cm": [float(q25), float(q75)], "n": int(errors_m.size)}


def stereo_limit_m(
    rig: StereoRig, distance_m: float | np.ndarray, sigma_d_px: float = SIGMA_D_PX
) -> float | np.ndarray:
    """sigma_Z = Z^2 sigma_d / (f B): the range error a disparity error of `sigma_d_px` gives
    at `distance_m`, f the two cameras' mean horizontal scale (pixels) and B the baseline, as
    `rover-vision camera rig` gives its range step. No method that triangulates matched pixels
    does better, so a figure near it is as good as the rig allows. Z is taken as the range
    (exact on the optical axis)."""
    focal_px = (rig.left.hs + rig.right.hs) / 2
    return np.asarray(distance_m, float) ** 2 * sigma_d_px / (focal_px * rig.baseline)
