"""Independent published numbers: VisionWorkbench, mrcal, ALE, and the real ISRO and Mars 2020 models.

Sources (numbers copied from their tests, not computed by us):
- VisionWorkbench src/vw/Camera/tests/TestCAHVModel.cxx, TestCAHVORModel.cxx,
  TestCAHVOREModel.cxx and cahvor.txt;
- mrcal test/test-projections.py (its CAHVOR/CAHVORE cases);
- DOI-USGS/ale tests/pytests/test_cahvor_mixin.py.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from camera_fixtures import ISRO, M2020_PNGS, isro_rig, pixel_grid

from rovervision.camera import (
    CAHV,
    CAHVOR,
    CAHVORE,
    StereoRig,
    image_size_mismatch,
    linearize_model,
    parse_component_list,
    parse_model,
    triangulate,
)

VW_PIXELS = np.array([[i, j] for i in range(100, 1000, 100) for j in range(100, 1000, 100)], float)

VW_CAHVORE = CAHVORE(
    c=(0.606185, -0.043367, -0.234891),
    a=(0.712013, 0.037316, 0.701174),
    h=(353.341, 474.873, 350.82),
    v=(44.0102, 16.904, 683.916),
    o=(0.712953, 0.038186, 0.700171),
    r=(3e-06, -0.013032, -0.00754),
    e=(0.000942, 0.00228, 0.001613),
    model_type=3,
    linearity=0.37,
    image_size=(1024, 1024),
)


def forward_reverse(model, distance=30.0):
    origins, directions = model.unproject(VW_PIXELS)
    return model.project(origins + distance * directions)


def test_visionworkbench_cahv_forward_reverse():
    model = CAHV(
        c=(0.606583, -0.036214, -0.234717),
        a=(0.708256, -0.0113108, 0.705866),
        h=(365.881, 275.126, 361.931),
        v=(173.589, -3.95587, 550.402),
    )
    np.testing.assert_allclose(forward_reverse(model), VW_PIXELS, atol=1e-9)  # VW asks 1e-2


def test_visionworkbench_cahvor_forward_reverse():
    model = CAHVOR(
        c=(0.491222, -0.0717236, -1.24143),
        a=(0.921657, -0.230518, 0.312107),
        h=(757.076, 1071.6, 160.227),
        v=(91.7479, -27.7504, 1319.48),
        o=(0.920759, -0.206185, 0.331197),
        r=(0.00096, -0.002183, 0.018547),
    )
    np.testing.assert_allclose(forward_reverse(model), VW_PIXELS, atol=1e-9)


def test_visionworkbench_cahvor_file_with_a_comment_line():
    text = (
        "BLAH BLAH I'm a Comment\n"
        "C = 76.000000 -34.000000 20.000000\n"
        "A = 0.267261 0.534522 0.801784\n"
        "H = 1300.000000 123.000000 456.000000\n"
        "V = 345.000000 900.000000 157.000000\n"
        "O = 0.371391 0.557086 0.742781\n"
        "R = 1.000000 -1.000000 1.000000\n"
    )
    model = parse_model(text, units="m")
    assert isinstance(model, CAHVOR)
    np.testing.assert_allclose(model.a, np.array([1, 2, 3]) / np.sqrt(14), atol=1e-5)
    np.testing.assert_allclose(model.o, np.array([2, 3, 4]) / np.sqrt(29), atol=1e-5)
    np.testing.assert_allclose(model.r, [1, -1, 1])


def test_visionworkbench_cahvore_forward_reverse():
    np.testing.assert_allclose(forward_reverse(VW_CAHVORE), VW_PIXELS, atol=1e-9)  # VW asks 3e-2


def test_visionworkbench_cahvore_linearize():
    linear = linearize_model(VW_CAHVORE).model
    np.testing.assert_allclose(linear.c, (0.606185, -0.043367, -0.234891), atol=1e-5)
    np.testing.assert_allclose(linear.a, (0.712254, 0.0290096, 0.701322), atol=1e-5)
    np.testing.assert_allclose(linear.h, (358.009, 279.762, 354.175), atol=1e-2)
    np.testing.assert_allclose(linear.v, (177.463, 13.6499, 548.543), atol=1e-2)


# mrcal's canonical camera: C = 0, A = z, H = (fx, 0, cx), V = (0, fy, cy),
# O = (sin(alpha) cos(beta), sin(beta), cos(alpha) cos(beta)).
MRCAL_INTRINSICS = (4842.918, 4842.771, 1970.528, 1085.302, -0.001, 0.002, -0.637, -0.002, 0.016)
MRCAL_POINTS = np.array([[1.0, 2.0, 10.0], [-1.1, 0.3, 1.0], [-0.9, -1.5, 1.0]])


def mrcal_model(pupil=None, linearity=1.0):
    fx, fy, cx, cy, alpha, beta, r0, r1, r2 = MRCAL_INTRINSICS
    parts = {
        "c": (0.0, 0.0, 0.0),
        "a": (0.0, 0.0, 1.0),
        "h": (fx, 0.0, cx),
        "v": (0.0, fy, cy),
        "o": (np.sin(alpha) * np.cos(beta), np.sin(beta), np.cos(alpha) * np.cos(beta)),
        "r": (r0, r1, r2),
    }
    if pupil is None:
        return CAHVOR(**parts)
    kind = {0.0: 2, 1.0: 1}.get(linearity, 3)
    return CAHVORE(**parts, e=pupil, model_type=kind, linearity=linearity)


def test_mrcal_cahvor_projection():
    expected = [
        [2143.17840406, 1442.93419919],
        [-92.63813066, 1653.09646897],
        [-249.83199315, -2606.46477164],
    ]
    np.testing.assert_allclose(mrcal_model().project(MRCAL_POINTS), expected, atol=1e-6)


@pytest.mark.parametrize(
    ("pupil", "linearity", "expected"),
    [
        (
            (1e-8, 2e-8, 3e-8),
            0.0,
            [
                [2140.34076919, 1437.37148001],
                [496.63465931, 1493.31670636],
                [970.11788123, -568.30114806],
            ],
        ),
        (
            (1e-2, 2e-2, 3e-2),
            0.0,
            [
                [2140.35607966, 1437.40149368],
                [489.05797783, 1495.37110356],
                [954.60918375, -594.21144463],
            ],
        ),
        (
            (1e-2, 2e-2, 3e-2),
            0.4,
            [
                [2140.80289923, 1438.2774104],
                [423.27156274, 1513.20891648],
                [872.53696336, -731.32905711],
            ],
        ),
    ],
)
def test_mrcal_cahvore_projection(pupil, linearity, expected):
    """mrcal's CAHVORE references project the unit vector p/|p| (the model is non-central)."""
    model = mrcal_model(pupil, linearity)
    unit_points = MRCAL_POINTS / np.linalg.norm(MRCAL_POINTS, axis=1, keepdims=True)
    np.testing.assert_allclose(model.project(unit_points), expected, atol=1e-6)
    # and back: each pixel's ray passes through its point (mrcal checks 1e-6 rad)
    origins, directions = model.unproject(np.asarray(expected))
    to_point = unit_points - origins
    cosines = np.sum(to_point * directions, axis=1) / np.linalg.norm(to_point, axis=1)
    assert np.all(np.arccos(np.clip(cosines, -1, 1)) < 1e-6)


def test_ale_msl_internal_quantities():
    model = CAHV(
        c=(6.831825e-01, 5.243722e-01, -1.955875e00),
        a=(-3.655151e-01, 5.396012e-01, 7.584387e-01),
        h=(-1.156881e04, -7.518712e03, 6.618359e02),
        v=(5.843885e03, -8.213856e03, 9.438374e03),
    )
    # ALE uses A as written; |A| = 1 to 2e-7 here, so the unit-A values agree to that.
    assert model.hs == pytest.approx(13796.844341513603, rel=1e-6)
    assert model.hc == pytest.approx(673.4306859859296, rel=1e-6)
    assert model.vs == pytest.approx(13796.847423351614, rel=1e-6)
    assert model.vc == pytest.approx(590.1933422831007, rel=1e-6)


def test_isro_navcam_rig():
    left, right = isro_rig()
    rig = StereoRig(left, right)
    assert rig.baseline == pytest.approx(0.24206, abs=5e-6)
    assert left.image_size == right.image_size == (1024, 1024)
    assert left.hs == pytest.approx(1399.8, abs=0.1)  # the source's RQ decomposition
    assert left.vs == pytest.approx(1402.6, abs=0.1)
    assert (left.hc, left.vc) == pytest.approx((491.5, 473.6), abs=0.1)
    assert (right.hs, right.vs) == pytest.approx((1401.2, 1400.4), abs=0.1)
    assert (right.hc, right.vc) == pytest.approx((498.7, 489.6), abs=0.1)
    assert np.linalg.norm(left.a) == pytest.approx(1.0136, abs=1e-4)  # kept as written
    # The frame is x forward, y left, z up: the left camera is at +y, both look forward and down.
    assert left.center[1] > 0 > right.center[1]
    assert left.unit_axis[0] > 0.98 and left.unit_axis[2] < 0
    point = left.center + 5.0 * left.unit_axis
    xyz, miss = triangulate(left, right, left.project(point), right.project(point))
    assert np.linalg.norm(xyz[0] - left.center) == pytest.approx(5.0, abs=1e-9)
    assert miss[0] < 1e-9


def test_isro_models_are_millimetres_only_when_told():
    text = (ISRO / "ch3_nav_left_cahv.txt").read_text()
    in_mm = parse_model(text, units="mm")
    as_m = parse_model(text, units="m")
    np.testing.assert_allclose(as_m.c, 1000.0 * in_mm.c)
    with pytest.raises(ValueError, match="units must be one of"):
        parse_model(text, units="cm")
    with pytest.raises(TypeError):
        parse_model(text)


def m2020_model(name: str):
    meta = json.loads((ISRO / f"{name}-metadata.json").read_text())
    return parse_component_list(meta["camera_model_component_list"], units="m"), meta


NLF = "NLF_0670_0726421423_362ECM_N0320604NCAM08111_01_095J01"
NRF = "NRF_0731_0731848568_991ECM_N0361610NCAM12731_04_195J01"


def png_size(name: str) -> tuple[int, int]:
    path = M2020_PNGS / f"{name}.png"
    if not path.exists():
        pytest.skip(f"{path} is not on this machine (the shared real-data folder)")
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return image.shape[1], image.shape[0]


def test_mars2020_right_model_fits_its_png():
    model, meta = m2020_model(NRF)
    assert isinstance(model, CAHVORE) and model.model_type == 2 and model.linearity == 0.0
    assert meta["dimension"] == "(1288,968)"
    size = (1288, 968)
    assert image_size_mismatch(model, size) is None
    pixels = pixel_grid(size, step=7)
    origins, directions = model.unproject(pixels)
    assert np.all(np.isfinite(directions))
    assert np.abs(model.project(origins + 3.0 * directions) - pixels).max() < 1e-9


def test_a_principal_point_far_off_the_image_is_flagged_without_its_tile():
    """Sol 670's model is its full-resolution corner tile's, with the principal point two tile
    widths away: alone, with no subframe to say where the tile lies, the image check flags it
    (the Mars 2020 reader goes by the tile: test_archive_m2020.py); 4x smaller, it fits."""
    model, _ = m2020_model(NLF)
    reason = image_size_mismatch(model, (1288, 968))
    assert reason is not None and "principal point (2594.8, 1942.6)" in reason
    assert image_size_mismatch(model.scaled(0.25), (1288, 968)) is None


def test_mars2020_png_sizes_are_as_their_metadata_says():
    assert png_size(NRF) == (1288, 968)
    assert png_size(NLF) == (1288, 968)
