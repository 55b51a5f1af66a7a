"""The renderer's texture below the mesh: level-of-detail pyramids, band-limited mesh heights,
and texture that holds its contrast and agrees between the cameras of a pair at range."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import roverpipeline.synth.terrain as terrain_module
from roverpipeline.synth.objects import ObjectMeshes
from roverpipeline.synth.render import build_scene, cast, pixel_angle, render_view
from roverpipeline.synth.rigs import make_rig
from roverpipeline.synth.terrain import Pyramid, _axis, _fractal_noise, grid_heights, make_terrain

SUN = np.array([np.cos(np.radians(20.0)), 0.3, np.sin(np.radians(20.0))])
SUN /= np.linalg.norm(SUN)


def no_objects() -> ObjectMeshes:
    """A site without rocks or hardware."""
    empty = np.zeros((0, 3))
    return ObjectMeshes(
        empty,
        np.zeros((0, 3), np.uint32),
        empty,
        np.zeros(0, np.uint32),
        np.zeros(0, np.uint8),
        np.zeros(0, np.float32),
        (),
    )


@pytest.fixture(scope="module")
def plain():
    """A small site without craters, objects or tracks: texture and relief alone; beyond its
    4 m half-size the mesh is coarse and the periodic fields carry on."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(terrain_module, "sample_craters", lambda *args: ())
        terrain = make_terrain(
            np.random.default_rng(5), path=np.zeros((1, 2)), half_size=4.0, fine_half=2.0
        )
    return build_scene(terrain, no_objects())


def test_pyramid_levels_are_the_field_band_limited():
    n = 90  # halves to 45, 22, 11, 6, 3 and the mean: odd and even sizes
    field = 2.0 + np.random.default_rng(3).standard_normal((n, n))  # white: all bands alike
    pyramid = Pyramid.of_fields([field], period=1.8)
    assert list(pyramid.sizes) == [90, 45, 22, 11, 6, 3, 1]
    spectrum = np.fft.fft2(field) / n**2
    variances = []
    for index, m in enumerate(pyramid.sizes):
        level = pyramid.level(index)[..., 0].astype(np.float64)
        assert level.mean() == pytest.approx(field.mean(), abs=1e-5)
        k = np.fft.fftfreq(m, d=1.0 / m).astype(int)
        keep = np.abs(k) <= (m - 1) // 2 if m < n else np.ones(m, bool)
        own = np.fft.fft2(level) / m**2
        # the field's own Fourier terms below the level's band, nothing folded in from above
        np.testing.assert_allclose(
            own[np.ix_(keep, keep)], spectrum[np.ix_(k[keep] % n, k[keep] % n)], atol=1e-6
        )
        assert np.abs(own[~keep]).max(initial=0.0) < 1e-6  # no Nyquist term
        variances.append(level.var())
    assert all(np.diff(variances) < 0)
    assert variances[1] == pytest.approx(variances[0] / 4, rel=0.1)  # white: a quarter a level
    decimated = np.fft.fft2(field[::2, ::2]) / 45**2  # what point samples of it would hold
    k = np.fft.fftfreq(45, d=1.0 / 45).astype(int)
    assert np.abs(decimated - spectrum[np.ix_(k % n, k % n)]).max() > 0.01


def test_pyramid_reads_each_point_at_its_level_trilinearly():
    rng = np.random.default_rng(4)
    fields = [rng.standard_normal((64, 64)) for _ in range(3)]
    pyramid = Pyramid.of_fields(fields, period=1.28)
    i, j = rng.integers(-200, 200, 300), rng.integers(-200, 200, 300)
    at_texels = pyramid.sample(j * 0.02, i * 0.02, 0.0)  # periodic, texel (i, j) at (j, i) cell
    for channel in range(3):
        np.testing.assert_allclose(
            at_texels[:, channel], fields[channel][i % 64, j % 64], atol=1e-4
        )
    x, y = rng.uniform(-5, 5, 300), rng.uniform(-5, 5, 300)
    halfway = pyramid.sample(x, y, 1.5)
    np.testing.assert_allclose(
        halfway, (pyramid.sample(x, y, 1.0) + pyramid.sample(x, y, 2.0)) / 2, atol=1e-5
    )
    assert pyramid.level_of(np.array([0.001, 0.02, 0.04, 100.0])) == pytest.approx(
        [0.0, 0.0, 1.0, pyramid.top]
    )


def test_coarse_mesh_nodes_carry_the_band_limited_relief():
    cell, n = 0.02, 400
    field = _fractal_noise(np.random.default_rng(6), n, cell, 1.0)  # rough: most variance fine
    heights = Pyramid.of_fields([field], n * cell)
    xs = _axis(2.0, cell, 4.0, 60.0)
    z = grid_heights(heights, xs, xs)
    fine = np.flatnonzero(np.abs(xs) < 2.0 - 1e-3)  # the 2 cm cells (the edge nodes: 2.03)
    texels = np.rint(xs[fine] / cell).astype(int) % n
    np.testing.assert_allclose(z[np.ix_(fine, fine)], field[np.ix_(texels, texels)], atol=1e-4)
    spacing = np.gradient(xs)
    coarse = np.flatnonzero((spacing > 0.07) & (spacing < 0.09))  # about 2 levels coarser
    level = heights.level_of(spacing[coarse].max())
    assert 1.5 < level < 2.5
    mesh = z[np.ix_(coarse, coarse)]
    nodes = np.rint(xs[coarse] / cell).astype(int) % n
    point_samples = field[np.ix_(nodes, nodes)]  # what aliasing would give the mesh
    band_limited = heights.sample(*np.meshgrid(xs[coarse], xs[coarse]), level)[:, 0]
    assert mesh.var() == pytest.approx(band_limited.var(), rel=0.2)
    assert mesh.var() < 0.25 * point_samples.var()
    assert np.var(mesh - point_samples) > 0.7 * point_samples.var()  # the fine relief is gone


def test_a_point_seen_at_the_same_footprint_from_two_ranges_gets_the_same_texture(plain):
    u = np.array([1.0, 0.2, -0.5])
    u /= np.linalg.norm(u)
    gx, gy = np.meshgrid(np.linspace(2.5, 3.5, 40), np.linspace(-0.5, 0.5, 40))
    aim = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    directions = np.broadcast_to(u, aim.shape)
    angle = 1e-3
    points = cast(plain, aim - 20.0 * u, directions, ray_spacing=angle).point  # on the mesh
    near = cast(plain, points - 2.0 * u, directions, ray_spacing=angle)
    far = cast(plain, points - 8.0 * u, directions, ray_spacing=angle / 4)  # the same footprint
    np.testing.assert_allclose(near.range, 2.0, atol=1e-4)
    np.testing.assert_allclose(far.range, 8.0, atol=1e-4)
    np.testing.assert_allclose(far.albedo, near.albedo, rtol=1e-3)  # float32 hit points
    np.testing.assert_allclose(far.normal, near.normal, atol=1e-3)
    blurred = cast(plain, points - 8.0 * u, directions, ray_spacing=angle)  # 4 x the footprint
    assert blurred.albedo.std() < 0.8 * near.albedo.std()
    assert blurred.albedo.mean() == pytest.approx(near.albedo.mean(), rel=0.02)


PATCH = (4, 16)  # rows, columns: the far field is a thin band of rows


def band_patches(truth_range: np.ndarray, band: tuple[float, float]):
    """Slices of the PATCH-sized patches whose pixels all lie in the range band."""
    (height, width), (rows, columns) = truth_range.shape, PATCH
    for row in range(0, height - rows, rows):
        for column in range(0, width - columns, columns):
            patch = np.s_[row : row + rows, column : column + columns]
            if np.all((truth_range[patch] >= band[0]) & (truth_range[patch] < band[1])):
                yield patch


def test_texture_holds_its_contrast_and_agrees_between_the_cameras_at_range(plain):
    rig = make_rig("isro", (256, 256))
    ground = float(plain.terrain.height_at(np.zeros(1), np.zeros(1))[0])
    left, right = (
        m.moved(np.eye(3), np.array([0.0, 0.0, ground + 0.2])) for m in (rig.left, rig.right)
    )
    assert pixel_angle(left) == pytest.approx(4 / 1400, rel=0.01)  # 1024 px over 0.73 rad
    (radiance, view), (other, _) = (render_view(plain, c, SUN) for c in (left, right))
    h, w = radiance.shape
    ys, xs = np.mgrid[0:h, 0:w]
    origins, directions = left.unproject(np.stack([xs.ravel(), ys.ravel()], 1).astype(float))
    points = origins + np.nan_to_num(view.range.ravel())[:, None] * directions
    seen = right.project(points).reshape(h, w, 2).astype(np.float32)
    warped = cv2.remap(other.astype(np.float32), seen[..., 0], seen[..., 1], cv2.INTER_LINEAR)

    def scores(band: tuple[float, float]) -> tuple[float, float]:
        contrast, agreement = [], []
        for patch in band_patches(view.range, band):
            if not np.all((seen[patch] >= 0) & (seen[patch] <= w - 1)):
                continue  # out of the right camera's frame
            a, b = radiance[patch].ravel(), warped[patch].ravel()
            contrast.append(a.std() / a.mean())
            agreement.append(np.corrcoef(a, b)[0, 1])
        assert len(contrast) >= 6, band
        return float(np.median(contrast)), float(np.median(agreement))

    near_contrast, near_agreement = scores((1.5, 2.5))
    far_contrast, far_agreement = scores((8.0, 12.0))
    # 0.19 and 0.99 near, 0.08 and 0.80 at 8-12 m; read without footprints, the far field
    # is per-ray noise (0.15, 0.26), read isotropically at the footprint's mean width 0.63
    assert near_agreement > 0.95
    assert far_agreement > 0.7  # the same band-limited texture in both views
    assert far_contrast > 0.3 * near_contrast
