"""The NavCam detector: optics blur, vignetting, pixel response non-uniformity, photon and
read noise, gain, and 8-bit quantization like the real calibrated products."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

FULL_WELL_E = 20000.0
READ_NOISE_E = 12.0
PRNU_SIGMA = 0.008
VIGNETTING = 0.22  # relative fall-off at the image corners
PSF_SIGMA_PX = 0.6
BIAS_DN = 1.5


@dataclass(frozen=True)
class Detector:
    """One camera's fixed pattern: its PRNU map and vignetting, and its gain relative to nominal."""

    flat: np.ndarray  # (H, W) multiplicative response (vignetting x PRNU)
    gain: float

    @classmethod
    def create(cls, rng: np.random.Generator, size: tuple[int, int], gain: float = 1.0) -> Detector:
        width, height = size
        ys, xs = np.mgrid[0:height, 0:width]
        r2 = ((xs - (width - 1) / 2) ** 2 + (ys - (height - 1) / 2) ** 2) / (
            (width / 2) ** 2 + (height / 2) ** 2
        )
        vignetting = 1.0 - VIGNETTING * r2
        prnu = 1.0 + PRNU_SIGMA * rng.standard_normal((height, width))
        return cls(flat=(vignetting * prnu).astype(np.float64), gain=gain)


def exposure_for(
    radiance: np.ndarray, median_fraction: float = 0.36, ceiling: float = 1.05
) -> float:
    """Electrons per unit radiance that put the median of the lit scene at `median_fraction`
    of full well (about 90 DN), as the NavCam's auto-exposure would, unless that would clip
    more than the brightest 3 % of it (hardware, sunlit rock faces) past `ceiling` x full well."""
    lit = radiance[radiance > 0]
    if lit.size == 0:
        return FULL_WELL_E
    median, bright = np.percentile(lit, [50.0, 97.0])
    return min(median_fraction * FULL_WELL_E / float(median), ceiling * FULL_WELL_E / float(bright))


def expose(
    radiance: np.ndarray, detector: Detector, electrons_per_unit: float, rng: np.random.Generator
) -> np.ndarray:
    """The 8-bit image the detector reads out for a radiance image."""
    blurred = cv2.GaussianBlur(radiance.astype(np.float64), (0, 0), PSF_SIGMA_PX)
    electrons = np.clip(blurred * electrons_per_unit * detector.flat, 0.0, FULL_WELL_E)
    signal = rng.poisson(electrons).astype(np.float64) + rng.normal(
        0.0, READ_NOISE_E, electrons.shape
    )
    dn = signal * (255.0 / FULL_WELL_E) * detector.gain + BIAS_DN
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)
