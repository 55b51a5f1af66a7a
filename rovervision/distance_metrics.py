"""Distance errors the way the paper reports them: the absolute difference of the distance
from the left camera centre, median and IQR, in a band of distances (1-10 m)."""

from __future__ import annotations

import numpy as np

BAND_M = (1.0, 10.0)


def distance_errors(
    predicted: np.ndarray,
    reference: np.ndarray,
    origin: np.ndarray,
    band: tuple[float, float] = BAND_M,
) -> np.ndarray:
    """|distance(predicted) - distance(reference)| in metres, for reference points whose
    distance lies in `band` (NaN references are left out)."""
    reference_range = np.linalg.norm(reference - origin, axis=1)
    predicted_range = np.linalg.norm(predicted - origin, axis=1)
    inside = (
        np.isfinite(reference_range) & (reference_range >= band[0]) & (reference_range <= band[1])
    )
    return np.abs(predicted_range - reference_range)[inside & np.isfinite(predicted_range)]


def summary_cm(errors_m: np.ndarray) -> dict[str, float | list[float] | int]:
    """Median and IQR in centimetres, and the count."""
    if errors_m.size == 0:
        return {"median_cm": float("nan"), "iqr_cm": [float("nan"), float("nan")], "n": 0}
    q25, median, q75 = np.percentile(errors_m * 100, [25, 50, 75])
    return {"median_cm": float(median), "iqr_cm": [float(q25), float(q75)], "n": int(errors_m.size)}
