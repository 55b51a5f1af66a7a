"""The rig's cameras and images as COLMAP sees them: PINHOLE cameras posed on the rover
frame, and SIFT features in COLMAP's conventions.

COLMAP's PINHOLE camera has no skew and no distortion. A CAHV model whose image axes are
perpendicular maps onto it exactly; any other model (skewed CAHV such as the ISRO NavCams,
CAHVOR, CAHVORE) is linearized and its image resampled, so COLMAP sees the pixels of a
linear camera. COLMAP puts the centre of the first pixel at (0.5, 0.5), JPL at (0, 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap

from rovervision.camera.linearize import LinearizedCamera, linearize_model
from rovervision.camera.models import CAHV, CameraModel, CameraModelError
from rovervision.camera.rig import StereoRig

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP pixel = JPL pixel + 0.5
# A CAHV model is used as it is when dropping its skew moves no pixel by more than this.
SKEW_TOLERANCE_PX = 1e-4
# Where the rays of a non-central (CAHVORE) model are sampled to map pixels into its
# linearized image: the range linearize_model samples its resampling grid at.
MAPPING_RANGE_M = 10.0
# OpenCV 5.1's SIFT puts keypoints 0.25 px right of and below the feature (its first octave
# doubles the image with half-pixel-centred interpolation): measured on Gaussian blobs at
# known positions, at every scale (tests/test_place_colmap.py checks it).
OPENCV_SIFT_OFFSET_PX = 0.25
_SIFT_DESCRIPTOR_SCALE = 512.0  # COLMAP stores unit descriptors as uint8 of 512 x value


@dataclass(frozen=True, eq=False)
class ColmapCamera:
    """One rover-frame camera model as COLMAP sees it."""

    original: CameraModel
    pinhole: CAHV  # the JPL model of the image COLMAP sees, rover frame
    linearized: LinearizedCamera | None  # the resampling; None when COLMAP sees the original
    camera: pycolmap.Camera  # PINHOLE, COLMAP pixels
    cam_from_rig: pycolmap.Rigid3d  # rig frame = rover frame, metres

    def image(self, original_image: np.ndarray) -> np.ndarray:
        """The image COLMAP sees: the original, or the original resampled to `pinhole`."""
        if self.linearized is None:
            return original_image
        return self.linearized.resample(original_image)

    def colmap_pixels(self, original_px: np.ndarray) -> np.ndarray:
        """COLMAP pixels (N, 2) of the image COLMAP sees, for JPL pixels (N, 2) of the original.

        Where the image was resampled, each original pixel's ray is projected into the
        linearized model (NaN where the original pixel has no ray, or it points behind).
        """
        px = np.asarray(original_px, dtype=np.float64).reshape(-1, 2)
        if self.linearized is not None:
            origins, directions = self.original.unproject(px)
            px = self.pinhole.project(origins + MAPPING_RANGE_M * directions)
        return px + COLMAP_PIXEL_OFFSET


def _skew_shift_px(model: CAHV) -> float:
    """How far dropping the skew term moves the farthest pixel from its place."""
    k, _, _ = model.krt()
    _, height = model.image_size
    rows_from_centre = max(k[1, 2], height - 1 - k[1, 2]) / k[1, 1]
    return abs(k[0, 1]) * rows_from_centre


def colmap_camera(model: CameraModel, camera_id: int = 1) -> ColmapCamera:
    """The PINHOLE camera and cam_from_rig of a rover-frame model, resampling where needed."""
    if model.image_size is None:
        raise CameraModelError("a COLMAP camera needs the model's image_size: this model has none")
    linearized = None
    pinhole = model
    if not isinstance(model, CAHV) or _skew_shift_px(model) > SKEW_TOLERANCE_PX:
        linearized = linearize_model(model)
        pinhole = linearized.model
    k, r, t = pinhole.krt()
    if not (k[0, 0] > 0 and k[1, 1] > 0):
        raise CameraModelError("the model's image axes are mirrored: COLMAP needs fx, fy > 0")
    width, height = pinhole.image_size
    camera = pycolmap.Camera(
        model="PINHOLE",
        width=width,
        height=height,
        params=[
            k[0, 0],
            k[1, 1],
            k[0, 2] + COLMAP_PIXEL_OFFSET,
            k[1, 2] + COLMAP_PIXEL_OFFSET,
        ],
        camera_id=camera_id,
    )
    return ColmapCamera(
        original=model,
        pinhole=pinhole,
        linearized=linearized,
        camera=camera,
        cam_from_rig=pycolmap.Rigid3d(np.hstack([r, t[:, None]])),
    )


def known_cameras(rig: StereoRig) -> tuple[ColmapCamera, ColmapCamera]:
    """The rig's left and right cameras as `triangulate_known` uses them; a caller that
    triangulates pair after pair of one rig makes them once, as linearizing a skewed or
    distorted model is the costly part."""
    return colmap_camera(rig.left), colmap_camera(rig.right)


def triangulate_known(
    rig: StereoRig,
    left_px: np.ndarray,
    right_px: np.ndarray,
    cameras: tuple[ColmapCamera, ColmapCamera] | None = None,
) -> np.ndarray:
    """Rover-frame points (N, 3) seen at JPL pixels left_px and right_px (each (N, 2)) of
    the rig's original images, triangulated by COLMAP with the cameras known: the
    cross-check of our own triangulation. NaN where COLMAP finds no point. `cameras` are
    the rig's `known_cameras`, where the caller has them.
    """
    left_px = np.asarray(left_px, dtype=np.float64).reshape(-1, 2)
    right_px = np.asarray(right_px, dtype=np.float64).reshape(-1, 2)
    if len(left_px) != len(right_px):
        raise ValueError(f"{len(left_px)} left pixels but {len(right_px)} right pixels")
    views = cameras or known_cameras(rig)
    normalized = [
        view.camera.cam_from_img(view.colmap_pixels(px))
        for view, px in zip(views, (left_px, right_px))
    ]
    poses = [view.cam_from_rig.matrix() for view in views]
    points = np.full((len(left_px), 3), np.nan)
    for i, (xy_left, xy_right) in enumerate(zip(*normalized)):
        if np.all(np.isfinite(xy_left)) and np.all(np.isfinite(xy_right)):
            point = pycolmap.triangulate_point(*poses, xy_left, xy_right)
            if point is not None:
                points[i] = np.ravel(point)
    return points


def sift_features(
    image: np.ndarray, max_features: int, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV SIFT features of a grey uint8 image as a COLMAP database holds them.

    Keypoints (N, 4) float32: x, y in COLMAP pixels, scale, orientation (radians);
    descriptors (N, 128) uint8, L1-root normalized as COLMAP's own SIFT. OpenCV finds them
    about 9x faster than COLMAP's CPU SIFT.
    """
    found, descriptors = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(image, mask)
    if not found:
        return np.zeros((0, 4), np.float32), np.zeros((0, 128), np.uint8)
    keypoints = np.array(
        [(k.pt[0], k.pt[1], k.size / 2.0, np.radians(k.angle)) for k in found], np.float32
    )
    keypoints[:, :2] += COLMAP_PIXEL_OFFSET - OPENCV_SIFT_OFFSET_PX
    root = np.sqrt(descriptors / np.maximum(descriptors.sum(axis=1, keepdims=True), 1e-12))
    quantized = np.minimum(np.round(_SIFT_DESCRIPTOR_SCALE * root), 255).astype(np.uint8)
    return keypoints, quantized
