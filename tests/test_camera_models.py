"""CAHV, CAHVOR and CAHVORE: projection, back-projection, internals and validation."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from camera_fixtures import (
    SIZE,
    distorted_models,
    pinhole,
    pixel_grid,
    rotation,
    stereo_cahv,
    with_distortion,
)

from rovervision.camera import CAHV, CAHVOR, CAHVORE, CameraModelError


def scene_points(model, n=2000, seed=1):
    """Points in front of a camera, 0.5 to 40 m out, over its whole field of view."""
    rng = np.random.default_rng(seed)
    pixels = np.column_stack([rng.uniform(0, SIZE[0] - 1, n), rng.uniform(0, SIZE[1] - 1, n)])
    origins, directions = model.unproject(pixels)
    ranges = rng.uniform(0.5, 40.0, n)
    return pixels, origins + ranges[:, None] * directions


def test_cahv_matches_opencv_pinhole_projection():
    k = np.array([[1400.0, 0.0, 511.0], [0.0, 1402.0, 383.0], [0.0, 0.0, 1.0]])
    r = rotation(5.0, 12.0, -2.0)
    t = -r @ np.array([0.3, -0.2, 1.1])
    model = CAHV.from_krt(k, r, t)
    rng = np.random.default_rng(0)
    points = np.array([0.3, -0.2, 1.1]) + rng.uniform([2, -3, -2], [30, 3, 0], (500, 3))
    expected, _ = cv2.projectPoints(points, cv2.Rodrigues(r)[0], t, k, None)
    np.testing.assert_allclose(model.project(points), expected.reshape(-1, 2), atol=1e-8)


def test_internal_quantities_of_a_known_pinhole():
    model = pinhole([1.0, 2.0, 3.0], f=(1400.0, 1402.0), pp=(511.0, 383.0))
    assert model.hs == pytest.approx(1400.0, abs=1e-9)
    assert model.vs == pytest.approx(1402.0, abs=1e-9)
    assert model.hc == pytest.approx(511.0, abs=1e-9)
    assert model.vc == pytest.approx(383.0, abs=1e-9)
    assert model.theta == pytest.approx(-np.pi / 2, abs=1e-12)
    np.testing.assert_allclose(model.center, [1.0, 2.0, 3.0], atol=1e-12)
    for axis in (model.h_prime, model.v_prime):
        assert np.linalg.norm(axis) == pytest.approx(1.0)
        assert axis @ model.unit_axis == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(np.cross(model.h_prime, model.v_prime), model.unit_axis, atol=1e-12)


def test_krt_and_projection_matrix_round_trip_with_skew():
    left, _ = stereo_cahv()  # has 0.8 px of skew
    k, r, t = left.krt()
    assert k[0, 1] == pytest.approx(0.8, abs=1e-9)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    _, points = scene_points(left)
    for rebuilt in (
        CAHV.from_krt(k, r, t),
        CAHV.from_projection_matrix(-3.7 * left.projection_matrix()),
    ):
        np.testing.assert_allclose(rebuilt.project(points), left.project(points), atol=1e-9)
        np.testing.assert_allclose(rebuilt.center, left.center, atol=1e-12)


def test_unnormalized_axis_is_used_as_written():
    """Scaling H, V and A together is the same camera; scaling A alone is not."""
    left, _ = stereo_cahv()
    together = CAHV(c=left.c, a=1.016 * left.a, h=1.016 * left.h, v=1.016 * left.v)
    alone = CAHV(c=left.c, a=1.016 * left.a, h=left.h, v=left.v)
    _, points = scene_points(left)
    np.testing.assert_allclose(together.project(points), left.project(points), atol=1e-9)
    assert np.abs(alone.project(points) - left.project(points)).max() > 1.0
    np.testing.assert_array_equal(together.a, 1.016 * left.a)  # kept as written


@pytest.mark.parametrize("name", ["CAHV", *distorted_models()])
def test_project_unproject_round_trip_over_the_whole_image(name):
    model = stereo_cahv()[0] if name == "CAHV" else distorted_models()[name]
    pixels = pixel_grid(SIZE, step=3)
    origins, directions = model.unproject(pixels)
    assert np.all(np.isfinite(directions))
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-12)
    assert np.all(directions @ model.unit_axis > 0), "rays must point into the scene"
    for distance in (0.3, 5.0, 1000.0):
        reprojected = model.project(origins + distance * directions)
        assert np.abs(reprojected - pixels).max() < 1e-9


@pytest.mark.parametrize("name", list(distorted_models()))
def test_distorted_models_move_pixels_away_from_the_linear_part(name):
    model = distorted_models()[name]
    linear = CAHV(c=model.c, a=model.a, h=model.h, v=model.v)
    _, points = scene_points(linear)
    shift = np.linalg.norm(model.project(points) - linear.project(points), axis=1)
    assert shift.max() > 1.0


def test_cahvore_with_moving_pupil_is_non_central():
    model = distorted_models()["CAHVORE1"]
    origins, _ = model.unproject(np.array([[511.0, 383.0], [0.0, 0.0], [1023.0, 767.0]]))
    assert np.linalg.norm(origins[1] - origins[0]) > 1e-5
    central = dataclasses.replace(model, e=np.zeros(3))
    central_origins, _ = central.unproject(np.array([[0.0, 0.0], [1023.0, 767.0]]))
    np.testing.assert_allclose(central_origins, np.tile(model.c, (2, 1)), atol=0)


def test_cahvore_without_pupil_and_linearity_one_equals_cahvor():
    """Gennery's CAHVORE with E = 0 and L = 1 is the CAHVOR model with the same R (in chi^2 = tau)."""
    left, _ = stereo_cahv()
    cahvor = with_distortion(left, "CAHVOR")
    cahvore = CAHVORE(
        c=cahvor.c, a=cahvor.a, h=cahvor.h, v=cahvor.v, o=cahvor.o, r=cahvor.r, e=np.zeros(3)
    )
    _, points = scene_points(left)
    np.testing.assert_allclose(cahvore.project(points), cahvor.project(points), atol=1e-9)


def test_points_behind_the_camera_do_not_project():
    models = distorted_models()
    for model in (stereo_cahv()[0], models["CAHVOR"], models["CAHVORE1"]):
        behind = model.c - 3.0 * model.unit_axis
        assert np.all(np.isnan(model.project(behind)))
    # Below linearity 1 (fish-eye: 0) a lens sees past 90 degrees off its axis, as JPL's
    # theta * |L| <= pi/2 rule allows; a perspective lens does not.
    fisheye = models["CAHVORE2"]
    sideways = fisheye.c + fisheye.h_prime - 0.2 * fisheye.unit_axis
    assert np.all(np.isfinite(fisheye.project(sideways)))
    assert np.all(np.isnan(models["CAHVORE1"].project(sideways)))


def test_shapes_are_kept():
    left, _ = stereo_cahv()
    grid = np.zeros((4, 5, 2)) + 100.0
    origins, directions = left.unproject(grid)
    assert origins.shape == directions.shape == (4, 5, 3)
    assert left.project(origins + directions).shape == (4, 5, 2)
    assert left.project(left.c + left.unit_axis).shape == (2,)
    with pytest.raises(ValueError, match="shape"):
        left.project(np.zeros((3, 2)))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"a": [0.0, 0.0, 0.0]}, "A is a zero vector"),
        ({"h": [0.0, 0.0, 0.0]}, "H is a zero vector"),
        ({"c": [np.nan, 0.0, 0.0]}, "C is not finite"),
        ({"v": [1.0, np.inf, 0.0]}, "V is not finite"),
        ({"a": [1.0, 2.0]}, "A must have 3 components"),
        ({"image_size": (0, 10)}, "image_size must be positive"),
    ],
)
def test_degenerate_or_non_finite_models_are_refused(change, message):
    left, _ = stereo_cahv()
    with pytest.raises(CameraModelError, match=message):
        dataclasses.replace(left, **change)


def test_axis_parallel_to_h_or_v_is_refused():
    left, _ = stereo_cahv()
    with pytest.raises(CameraModelError, match="A is parallel to H"):
        dataclasses.replace(left, h=5.0 * left.a)
    with pytest.raises(CameraModelError, match="A is parallel to V"):
        dataclasses.replace(left, v=-2.0 * left.a)
    with pytest.raises(CameraModelError, match="parallel image axes"):
        dataclasses.replace(left, v=left.h + 3.0 * left.a)


def test_cahvor_and_cahvore_specific_checks():
    model = distorted_models()["CAHVORE1"]
    with pytest.raises(CameraModelError, match="O points away from A"):
        dataclasses.replace(model, o=-model.o)
    with pytest.raises(CameraModelError, match="O is a zero vector"):
        dataclasses.replace(distorted_models()["CAHVOR"], o=np.zeros(3))
    with pytest.raises(CameraModelError, match="type must be 1, 2 or 3"):
        dataclasses.replace(model, model_type=4)
    with pytest.raises(CameraModelError, match="type 2 has linearity 0"):
        dataclasses.replace(model, model_type=2, linearity=0.5)
    with pytest.raises(CameraModelError, match="linearity is not finite"):
        dataclasses.replace(model, model_type=3, linearity=np.nan)


def test_models_are_immutable_values():
    left, _ = stereo_cahv()
    with pytest.raises(dataclasses.FrozenInstanceError):
        left.c = np.zeros(3)
    with pytest.raises(ValueError):
        left.c[0] = 1.0
    assert left == dataclasses.replace(left)
    assert hash(left) == hash(dataclasses.replace(left))
    assert left != dataclasses.replace(left, c=left.c + 1e-9)
    assert CAHVOR is not CAHVORE
