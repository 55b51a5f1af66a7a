"""Triangulation, model arithmetic and epipolar rectification."""

from __future__ import annotations

import numpy as np
import pytest
from camera_fixtures import (
    SIZE,
    distorted_models,
    isro_rig,
    pixel_grid,
    rotation,
    stereo_cahv,
    with_distortion,
)

from rovervision.camera import (
    CAHV,
    CameraModelError,
    linearize_model,
    linearize_pair,
    triangulate,
    triangulate_rays,
)
from rovervision.camera.linearize import _homography_map, _project_pixels


def known_points(n=5000, seed=3):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(0.5, 30.0, n), rng.uniform(-8, 8, n), rng.uniform(-1.0, 0.5, n)]
    )


def visible(left, right, points):
    pl, pr = left.project(points), right.project(points)
    w, h = SIZE
    keep = np.all(np.isfinite(pl) & np.isfinite(pr), axis=1)
    keep &= (pl[:, 0] >= 0) & (pl[:, 0] <= w - 1) & (pl[:, 1] >= 0) & (pl[:, 1] <= h - 1)
    keep &= (pr[:, 0] >= 0) & (pr[:, 0] <= w - 1) & (pr[:, 1] >= 0) & (pr[:, 1] <= h - 1)
    return points[keep], pl[keep], pr[keep]


@pytest.mark.parametrize("kind", ["CAHV", "CAHVOR", "CAHVORE1", "CAHVORE2", "CAHVORE3"])
def test_project_then_triangulate_returns_the_point(kind):
    left, right = stereo_cahv()
    if kind != "CAHV":
        base = "CAHVOR" if kind == "CAHVOR" else "CAHVORE"
        model_type = int(kind[-1]) if base == "CAHVORE" else 1
        linearity = {1: 1.0, 2: 0.0, 3: 0.37}[model_type]
        left = with_distortion(left, base, model_type, linearity)
        right = with_distortion(right, base, model_type, linearity)
    points, pl, pr = visible(left, right, known_points())
    assert len(points) > 1000
    xyz, miss = triangulate(left, right, pl, pr)
    relative = np.linalg.norm(xyz - points, axis=1) / np.linalg.norm(points - left.center, axis=1)
    assert relative.max() < 1e-9
    assert miss.max() < 1e-9


def test_miss_distance_is_the_gap_between_skew_rays():
    o1, u1 = np.array([[0.0, 0.0, 0.0]]), np.array([[1.0, 0.0, 0.0]])
    o2, u2 = np.array([[2.0, 1.0, 0.3]]), np.array([[0.0, -1.0, 0.0]])
    xyz, miss = triangulate_rays(o1, u1, o2, u2)
    np.testing.assert_allclose(xyz, [[2.0, 0.0, 0.15]])
    np.testing.assert_allclose(miss, [0.3])


def test_parallel_and_behind_rays_are_invalid_not_numbers():
    o1 = np.array([[0.0, 0.0, 0.0]] * 3)
    o2 = np.array([[0.0, -0.24, 0.0]] * 3)
    u1 = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    u2 = np.array(
        [[1.0, 0.0, 0.0], [-0.9, 0.1, 0.0], [1.0, 0.01, 0.0]]  # parallel; behind; fine (24 m ahead)
    )
    u2 /= np.linalg.norm(u2, axis=1, keepdims=True)
    xyz, miss = triangulate_rays(o1, u1, o2, u2)
    assert np.all(np.isnan(xyz[:2])) and np.all(np.isnan(miss[:2]))
    np.testing.assert_allclose(xyz[2], [24.0, -0.0, 0.0], atol=1e-9)


def test_pixels_without_rays_triangulate_to_nan():
    left, right = stereo_cahv()
    xyz, miss = triangulate(left, right, [[np.nan, 10.0]], [[10.0, 10.0]])
    assert np.all(np.isnan(xyz)) and np.isnan(miss[0])


@pytest.mark.parametrize(
    "model", [stereo_cahv()[0], *distorted_models().values()], ids=lambda m: type(m).__name__
)
def test_scaled_model_matches_a_resampled_grid(model):
    _, points = visible(*stereo_cahv(), known_points())[:2], known_points()
    full = model.project(points)
    quarter = model.scaled(0.25)
    assert quarter.image_size == (SIZE[0] // 4, SIZE[1] // 4)
    np.testing.assert_allclose(quarter.project(points), 0.25 * (full + 0.5) - 0.5, atol=1e-9)
    np.testing.assert_allclose(
        model.scaled(0.5, half_pixel=False).project(points), 0.5 * full, atol=1e-9
    )
    with pytest.raises(CameraModelError, match="positive"):
        model.scaled(0.0)


def test_shifted_model_is_the_subframe():
    left, _ = stereo_cahv()
    points = known_points(200)
    sub = left.shifted(100.0, 40.0, image_size=(256, 256))
    np.testing.assert_allclose(sub.project(points), left.project(points) - [100.0, 40.0], atol=1e-9)
    assert sub.image_size == (256, 256)


@pytest.mark.parametrize(
    "model", [stereo_cahv()[0], *distorted_models().values()], ids=lambda m: type(m).__name__
)
def test_moved_model_sees_moved_points_at_the_same_pixels(model):
    rot = rotation(30.0, -5.0, 2.0)
    shift = np.array([10.0, -3.0, 0.5])
    points = known_points(500)
    moved = model.moved(rot, shift)
    np.testing.assert_allclose(
        moved.project(points @ rot.T + shift), model.project(points), atol=1e-8
    )
    with pytest.raises(CameraModelError, match="orthonormal"):
        model.moved(2 * np.eye(3), shift)
    with pytest.raises(CameraModelError, match="reflection"):
        model.moved(np.diag([1.0, 1.0, -1.0]), shift)


@pytest.mark.parametrize("kind", ["CAHV", "CAHVOR", "CAHVORE2"])
def test_epipolar_pair_puts_points_on_one_row(kind):
    left, right = stereo_cahv()
    if kind != "CAHV":
        left, right = (
            with_distortion(m, kind[:6] if kind == "CAHVOR" else "CAHVORE", 2, 0.0)
            for m in (left, right)
        )
    pair = linearize_pair(left, right)
    a, b = pair.left.model, pair.right.model
    np.testing.assert_array_equal(a.a, b.a)
    np.testing.assert_array_equal(a.v, b.v)
    points, _, _ = visible(left, right, known_points())
    pl, pr = a.project(points), b.project(points)
    np.testing.assert_allclose(pl[:, 1], pr[:, 1], atol=1e-9)
    assert np.all(pl[:, 0] - pr[:, 0] > 0), "disparity is positive for points in front"
    # the grids send each aligned pixel to where the original camera saw that point
    for linear, original, px in ((pair.left, left, pl), (pair.right, right, pr)):
        inside = np.all((px >= 1) & (px <= np.array(SIZE) - 2), axis=1)
        col, row = np.round(px[inside]).astype(int).T
        expected = original.project(
            linear.model.unproject(np.column_stack([col, row]).astype(float))[0]
            + 10.0 * linear.model.unproject(np.column_stack([col, row]).astype(float))[1]
        )
        np.testing.assert_allclose(linear.source_map[row, col], expected, atol=2e-3)
        # every pixel of the original lies inside the aligned view
        at = linear.model.project(
            original.unproject(pixel_grid(SIZE, step=16))[1] * 10.0 + original.center
        )
        width, height = linear.model.image_size
        assert np.all((at >= 0) & (at <= np.array([width - 1, height - 1])))


def test_the_aligned_views_cover_a_quadrant_tile_wherever_its_axis_lies():
    """The upper-left quadrant of a sensor, as the Mars 2020 feed delivers its tiles: the
    model's principal point lies at the tile's lower right corner."""
    full = [with_distortion(m, "CAHVORE", 2, 0.0) for m in stereo_cahv()]
    tiles = [m.shifted(0, 0, image_size=(SIZE[0] // 2, SIZE[1] // 2)) for m in full]
    for tile in tiles:
        assert tile.hc > 0.9 * tile.image_size[0] and tile.vc > 0.9 * tile.image_size[1]
    pair = linearize_pair(*tiles)
    width, height = pair.left.model.image_size
    for linear, tile in ((pair.left, tiles[0]), (pair.right, tiles[1])):
        assert linear.model.hs == pytest.approx(np.mean([t.hs for t in tiles]), rel=1e-9)
        grid = pixel_grid(tile.image_size, step=8)
        origins, rays = tile.unproject(grid)
        at = linear.model.project(origins + 10.0 * rays)
        assert np.all((at >= 0) & (at <= np.array([width - 1, height - 1])))
        # and the aligned view holds little the tile did not see (its two cameras' union)
        seen = linear.source_map
        inside = (seen[..., 0] >= 0) & (seen[..., 1] >= 0)
        inside &= (seen[..., 0] <= tile.image_size[0] - 1) & (
            seen[..., 1] <= tile.image_size[1] - 1
        )
        assert inside.mean() > 0.6
    points, _, _ = visible(*full, known_points())
    rows = [m.model.project(points)[:, 1] for m in (pair.left, pair.right)]
    np.testing.assert_allclose(rows[0], rows[1], atol=1e-9)


def test_resampling_the_isro_pair_makes_rows_epipolar():
    left, right = isro_rig()
    pair = linearize_pair(left, right, scale=0.5)
    # a synthetic scene: a few bright points 2-15 m ahead, drawn into both original images
    rng = np.random.default_rng(5)
    points = left.center + rng.uniform([2, -2, -1.2], [15, 2, 0.3], (40, 3))
    images = []
    for model in (left, right):
        image = np.zeros((1024, 1024), np.uint8)
        for x, y in np.round(model.project(points)).astype(int):
            if 2 <= x < 1022 and 2 <= y < 1022:
                image[y - 2 : y + 3, x - 2 : x + 3] = 255
        images.append(image)
    rect_left, rect_right = pair.resample(*images)
    width, height = pair.left.model.image_size
    assert rect_left.shape == rect_right.shape == (height, width)
    assert 0.5 * 1024 < width < 0.6 * 1024  # half the original's scale, its edges included
    pl, pr = pair.left.model.project(points), pair.right.model.project(points)
    for (xl, yl), (xr, yr) in zip(np.round(pl).astype(int), np.round(pr).astype(int)):
        if 3 <= xl < width - 3 and 3 <= yl < height - 3 and 3 <= xr < width - 3:
            assert yl == yr
            assert rect_left[yl, xl] > 100 and rect_right[yr, xr] > 100


def test_a_margin_widens_the_aligned_views_at_the_same_scale():
    left, right = isro_rig()
    plain = linearize_pair(left, right, scale=0.5)
    wide = linearize_pair(left, right, scale=0.5, margin=0.1)
    for narrow, wider in ((plain.left, wide.left), (plain.right, wide.right)):
        np.testing.assert_allclose(wider.model.hs, narrow.model.hs)
        (w0, h0), (w1, h1) = narrow.model.image_size, wider.model.image_size
        assert w1 > 1.15 * w0 and h1 > 1.15 * h0
        # the plain view is the wide one's middle, pixel for pixel
        dx = round(wider.model.hc - narrow.model.hc)
        dy = round(wider.model.vc - narrow.model.vc)
        np.testing.assert_allclose(
            wider.source_map[dy : dy + h0, dx : dx + w0], narrow.source_map, atol=1e-3
        )
    points = left.center + np.array([[6.0, 0.5, -0.8], [3.0, -1.0, -1.0]])
    rows = [m.model.project(points)[:, 1] for m in (wide.left, wide.right)]
    np.testing.assert_allclose(rows[0], rows[1], atol=1e-9)  # still epipolar
    seen = wide.left.source_map
    corners = seen[[0, 0, -1, -1], [0, -1, 0, -1]]
    assert np.all(np.any((corners < 0) | (corners > 1023), axis=1))  # beyond the image


def test_linearize_needs_an_image_size_and_a_baseline():
    left, right = stereo_cahv()
    from dataclasses import replace

    with pytest.raises(CameraModelError, match="image_size"):
        linearize_model(replace(left, image_size=None))
    with pytest.raises(CameraModelError, match="no baseline"):
        linearize_pair(left, replace(right, c=left.c))


def test_linearized_single_camera_keeps_the_centre_and_covers_the_image():
    model = distorted_models()["CAHVORE3"]
    linear = linearize_model(model)
    np.testing.assert_array_equal(linear.model.c, model.c)
    grid = pixel_grid(SIZE, step=16)
    width, height = SIZE
    sampled = linear.source_map[grid[:, 1].astype(int), grid[:, 0].astype(int)]
    assert sampled[:, 0].min() >= -0.5 and sampled[:, 0].max() <= width - 0.5
    assert sampled[:, 1].min() >= -0.5 and sampled[:, 1].max() <= height - 0.5


def test_a_linear_model_resamples_by_the_homography_of_its_own_centre():
    """A CAHV model's aligned view (one centre, no distortion) is resampled by a homography:
    the same map as projecting each aligned pixel's ray, -1 where the ray lies behind the
    original (an aligned view turned 90 degrees away sees half of them so)."""
    left, right = isro_rig()
    pair = linearize_pair(left, right)
    width, height = pair.left.model.image_size
    xs, ys = np.meshgrid(np.arange(width), np.arange(height))
    for linear, original in ((pair.left, left), (pair.right, right)):
        np.testing.assert_array_equal(linear.source_map, _homography_map(linear.model, original))
        projected = _project_pixels(linear.model, original, xs, ys, 10.0)
        np.testing.assert_allclose(
            linear.source_map, projected.reshape(height, width, 2), rtol=0, atol=1e-3
        )
    # looking along the original's rows (H'), its own rows along the original's axis: the
    # right half of its rays lie in front of the original, the left half behind
    axes = np.stack([left.unit_axis, np.cross(left.h_prime, left.unit_axis), left.h_prime])
    wide = np.array([[20.0, 0.0, 31.5], [0.0, 20.0, 23.5], [0.0, 0.0, 1.0]])
    turned = CAHV.from_krt(wide, axes, -axes @ left.c, image_size=(64, 48))
    mapped = _homography_map(turned, left)
    xs, ys = np.meshgrid(np.arange(64), np.arange(48))
    projected = _project_pixels(turned, left, xs, ys, 10.0).reshape(48, 64, 2)
    behind = ~np.isfinite(projected).all(axis=2)
    assert 0.2 < behind.mean() < 0.8
    assert np.all(mapped[behind] == -1.0)
    np.testing.assert_allclose(mapped[~behind], projected[~behind], rtol=1e-6)  # float32
    with pytest.raises(CameraModelError, match="one centre"):
        _homography_map(turned, right)
