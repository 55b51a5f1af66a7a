"""The camera models as COLMAP sees them: the same pixels through our models and pycolmap's."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from camera_fixtures import pinhole

from roverpipeline.synth.rigs import make_rig
from rovervision.camera.rig import StereoRig
from rovervision.camera.triangulate import triangulate
from rovervision.place.colmap import (
    colmap_camera,
    known_cameras,
    sift_features,
    triangulate_known,
)


def scene_points(count: int = 200, seed: int = 0) -> np.ndarray:
    """Rover-frame points 3-8 m ahead on and above the ground (x forward, y left, z up)."""
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(3.0, 8.0, count), rng.uniform(-1.5, 1.5, count), rng.uniform(-0.6, 0.3, count)]
    )


def colmap_pixels_of(camera, points: np.ndarray) -> np.ndarray:
    """Where pycolmap's camera and cam_from_rig put rover-frame points (COLMAP pixels)."""
    in_camera = np.array([camera.cam_from_rig * p for p in points])
    return camera.camera.img_from_cam(in_camera)


def test_a_cahv_without_skew_is_used_as_it_is():
    model = pinhole([0.0, 0.12, 1.0], yaw=2.0, pitch=10.0, roll=1.5, skew=0.0)
    camera = colmap_camera(model)
    assert camera.linearized is None and camera.pinhole is model
    points = scene_points()
    ours = model.project(points)
    assert np.all(np.isfinite(ours))
    np.testing.assert_allclose(colmap_pixels_of(camera, points), ours + 0.5, atol=1e-6)
    np.testing.assert_allclose(camera.colmap_pixels(ours), ours + 0.5, atol=1e-12)


def test_the_skewed_isro_cahv_is_resampled_and_its_pixels_mapped():
    model = make_rig("isro", (512, 512)).left  # H' and V' 0.37 degrees from perpendicular
    camera = colmap_camera(model)
    assert camera.linearized is not None
    points = scene_points()
    np.testing.assert_allclose(
        colmap_pixels_of(camera, points), camera.pinhole.project(points) + 0.5, atol=1e-6
    )
    # a central model: an original pixel maps exactly to where its point lands
    np.testing.assert_allclose(
        camera.colmap_pixels(model.project(points)), colmap_pixels_of(camera, points), atol=1e-6
    )


def test_a_linearized_cahvore_projects_as_the_pycolmap_camera():
    model = make_rig("cahvore", (512, 512)).right
    camera = colmap_camera(model, camera_id=7)
    assert camera.linearized is not None and camera.camera.camera_id == 7
    assert camera.camera.model == pycolmap.CameraModelId.PINHOLE
    points = scene_points()
    np.testing.assert_allclose(
        colmap_pixels_of(camera, points), camera.pinhole.project(points) + 0.5, atol=1e-6
    )
    # non-central (E != 0): pixels are mapped along rays sampled at 10 m, so points at
    # 3-8 m land within a few thousandths of a pixel
    np.testing.assert_allclose(
        camera.colmap_pixels(model.project(points)), colmap_pixels_of(camera, points), atol=2e-3
    )


def test_the_resampled_image_shows_each_point_where_pycolmap_projects_it():
    model = make_rig("cahvore", (512, 512)).left
    camera = colmap_camera(model)
    point = np.array([[5.0, 0.4, -0.3]])
    x, y = np.round(model.project(point)[0]).astype(int)
    image = np.zeros((512, 512), np.uint8)
    image[y - 1 : y + 2, x - 1 : x + 2] = 255
    seen = camera.image(image).astype(float)
    rows, cols = np.mgrid[: seen.shape[0], : seen.shape[1]]
    centroid = np.array([(cols * seen).sum(), (rows * seen).sum()]) / seen.sum()
    expected = camera.colmap_pixels(np.array([[x, y]], float))[0] - 0.5
    np.testing.assert_allclose(centroid, expected, atol=0.1)


def test_a_model_without_image_size_is_refused():
    model = pinhole([0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="image_size"):
        colmap_camera(type(model)(c=model.c, a=model.a, h=model.h, v=model.v))


@pytest.mark.parametrize("noise_px", [0.0, 0.1])
def test_triangulate_known_agrees_with_our_triangulation(noise_px):
    rig = make_rig("isro", (1024, 1024))
    rng = np.random.default_rng(2)
    points = np.column_stack(  # 5 m ahead
        [np.full(300, 5.0), rng.uniform(-1.5, 1.5, 300), rng.uniform(-0.6, 0.3, 300)]
    )
    left = rig.left.project(points) + rng.normal(0.0, noise_px, (300, 2))
    right = rig.right.project(points) + rng.normal(0.0, noise_px, (300, 2))
    theirs = triangulate_known(StereoRig(rig.left, rig.right), left, right)
    ours, _ = triangulate(rig.left, rig.right, left, right)
    apart = np.linalg.norm(theirs - ours, axis=1)
    if noise_px == 0.0:
        assert apart.max() < 1e-9
        np.testing.assert_allclose(theirs, points, atol=1e-9)
    else:  # COLMAP's linear solution and our midpoint differ at second order in the noise
        assert np.median(apart) < 1e-4 and np.percentile(apart, 95) < 1e-3


def test_triangulate_known_with_the_rigs_cameras_made_once_gives_the_same_points():
    made = make_rig("isro", (512, 512))
    rig = StereoRig(made.left, made.right)
    rng = np.random.default_rng(4)
    points = np.column_stack([np.full(50, 4.0), rng.uniform(-1, 1, 50), rng.uniform(-0.5, 0.2, 50)])
    left, right = rig.left.project(points), rig.right.project(points)
    cameras = known_cameras(rig)
    np.testing.assert_array_equal(
        triangulate_known(rig, left, right, cameras), triangulate_known(rig, left, right)
    )


def test_triangulate_known_refuses_unequal_lists():
    rig = make_rig("isro", (512, 512))
    with pytest.raises(ValueError, match="3 left pixels but 2 right"):
        triangulate_known(StereoRig(rig.left, rig.right), np.zeros((3, 2)), np.zeros((2, 2)))


def blobs(size: int = 512, sigma: float = 2.5, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A grey image of Gaussian blobs and their centres (JPL pixels: (0, 0) the first centre)."""
    rng = np.random.default_rng(seed)
    centres = []
    while len(centres) < 60:
        c = rng.uniform(20, size - 20, 2)
        if all(np.hypot(*(c - o)) > 40 for o in centres):
            centres.append(c)
    rows, cols = np.mgrid[:size, :size].astype(float)
    image = sum(np.exp(-((cols - x) ** 2 + (rows - y) ** 2) / (2 * sigma**2)) for x, y in centres)
    return (20 + 200 * image / image.max()).astype(np.uint8), np.array(centres)


def test_sift_keypoints_sit_on_their_features_in_colmap_pixels():
    image, centres = blobs()
    keypoints, descriptors = sift_features(image, 4096)
    jpl = keypoints[:, :2] - 0.5
    nearest = np.linalg.norm(jpl[:, None] - centres[None], axis=2)
    on_blob = nearest.min(axis=1) < 1.0
    assert on_blob.sum() >= 50
    offsets = jpl[on_blob] - centres[nearest[on_blob].argmin(axis=1)]
    np.testing.assert_allclose(np.median(offsets, axis=0), 0.0, atol=0.03)
    assert descriptors.dtype == np.uint8 and descriptors.shape == (len(keypoints), 128)
    # L1-root normalized: unit length, stored as 512 x value
    np.testing.assert_allclose(np.linalg.norm(descriptors.astype(float), axis=1), 512, rtol=0.02)


def test_sift_features_of_a_blank_image_are_empty():
    keypoints, descriptors = sift_features(np.zeros((64, 64), np.uint8), 100)
    assert keypoints.shape == (0, 4) and descriptors.shape == (0, 128)
