"""Whether a rig's camera models and the matcher agree with the ground: a real archive has no
truth, but the rover stands on the ground it sees.

Whole-frame keypoints (as the training-set labelling matches them) are triangulated with the
pair's models; the ground in front of the rover is the plane that most of the nearer ones lie
on (RANSAC, then least squares on its inliers). The check reports the left camera's height
above that plane, the plane's tilt from the rig frame's x-y plane (the rover deck, in a rover
frame), the baseline, and each object's height above the plane.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rovervision.camera import StereoRig
from rovervision.training_set import LabelConfig, label_pair


@dataclass(frozen=True)
class GroundConfig:
    """The keypoints and the plane fit."""

    max_range_m: float = 12.0  # keypoints farther than this are left out of the fit
    inlier_m: float = 0.05  # a point within this of the plane is on it (regolith is not flat)
    iterations: int = 500
    min_inliers: int = 30
    seed: int = 0
    label: LabelConfig = field(default_factory=LabelConfig)


@dataclass(frozen=True)
class GroundCheck:
    """The ground plane of one pair, as seen from the left camera, and how well it held."""

    n_points: int
    n_inliers: int
    normal: np.ndarray  # unit normal of the plane, pointing to the camera's side
    camera_height_m: float  # distance of the left camera centre from the plane
    tilt_deg: float  # angle between the plane and the rig frame's x-y plane
    baseline_m: float
    rms_m: float  # of the inliers' distances to the plane
    ok: bool
    reason: str | None

    def height_above(self, points: np.ndarray, camera: np.ndarray) -> np.ndarray:
        """Heights (N,) of points above the plane, positive on the camera's side."""
        return (points - camera) @ self.normal + self.camera_height_m


def _plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid and unit normal of the least-squares plane through `points`."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre)
    return centre, vt[-1]


def fit_ground(points: np.ndarray, camera: np.ndarray, conf: GroundConfig) -> tuple:
    """RANSAC plane through `points` (N, 3): (centre, normal, inlier mask) or None."""
    near = np.linalg.norm(points - camera, axis=1) <= conf.max_range_m
    candidates = points[near]
    if len(candidates) < conf.min_inliers:
        return None
    rng = np.random.default_rng(conf.seed)
    best = np.zeros(len(candidates), bool)
    for _ in range(conf.iterations):
        sample = candidates[rng.choice(len(candidates), 3, replace=False)]
        normal = np.cross(sample[1] - sample[0], sample[2] - sample[0])
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        inliers = np.abs((candidates - sample[0]) @ (normal / norm)) <= conf.inlier_m
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < conf.min_inliers:
        return None
    centre, normal = _plane(candidates[best])
    inliers = np.abs((candidates - centre) @ normal) <= conf.inlier_m
    centre, normal = _plane(candidates[inliers])
    mask = np.zeros(len(points), bool)
    mask[np.flatnonzero(near)[inliers]] = True
    return centre, normal, mask


def check_ground(
    left: np.ndarray, right: np.ndarray, rig: StereoRig, conf: GroundConfig | None = None
) -> GroundCheck:
    """The ground plane under a pair's keypoints and what it says of the rig."""
    conf = conf or GroundConfig()
    camera = rig.left.center
    points = label_pair(left, right, rig, conf.label).xyz
    fit = fit_ground(points, camera, conf) if len(points) else None
    if fit is None:
        nan = float("nan")
        reason = f"no plane holds {conf.min_inliers} of {len(points)} keypoints"
        return GroundCheck(
            len(points), 0, np.full(3, np.nan), nan, nan, rig.baseline, nan, False, reason
        )
    centre, normal, inliers = fit
    if (camera - centre) @ normal < 0:
        normal = -normal
    height = float((camera - centre) @ normal)
    tilt = float(np.degrees(np.arccos(min(1.0, abs(normal[2])))))
    rms = float(np.sqrt(np.mean(((points[inliers] - centre) @ normal) ** 2)))
    return GroundCheck(
        len(points), int(inliers.sum()), normal, height, tilt, rig.baseline, rms, True, None
    )
