"""The per-band figures of `eval-distances` on arrays built by hand: which keypoints and
objects each band of true range holds, their medians, null for an empty band, and the stereo
limit beside them, against the formula worked out for a rig of known focal length and
baseline."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from camera_fixtures import ISRO
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.training.eval_distances import BAND_FIGURES, range_bands
from rovervision.camera import CAHV, StereoRig, read_model
from rovervision.distance_metrics import BAND_M, distance_errors, in_band, stereo_limit_m

NAN = math.nan
# f = 1000 px, B = 0.2 m: one pixel of disparity at Z is Z^2 / 200 m.
LEFT = CAHV(c=[0.0, 0.0, 0.0], a=[0.0, 0.0, 1.0], h=[1000.0, 0.0, 512.0], v=[0.0, 1000.0, 384.0])
RIG = StereoRig(LEFT, CAHV(c=[0.2, 0.0, 0.0], a=LEFT.a, h=LEFT.h, v=LEFT.v))

# Eight keypoints: three at 1-2 m (1.0 is in; 2.0 belongs to the next band), three at 2-5 m,
# one at 5-10 m, none at 10-20 m; one of unknown true range (a depth edge) and one beyond.
TRUE_RANGE = np.array([1.0, 1.5, 1.9, 2.0, 3.0, 4.99, 7.0, NAN, 25.0])
ERRORS_M = np.array([0.01, 0.03, 0.02, 0.05, 0.04, 0.06, 0.09, 0.5, 0.7])


def _per_point() -> dict[str, np.ndarray]:
    per_point = {name: ERRORS_M.copy() for name in BAND_FIGURES.values()}
    per_point["physics_vs_truth"][1] = NAN  # a keypoint the truth cannot score: left out
    per_point["cahv_vs_truth_pct"] = ERRORS_M / TRUE_RANGE
    return per_point


def _bands() -> list[dict]:
    objects = (np.array([0.01, 0.03, 0.002]), np.array([1.2, 1.8, 6.0]))
    return range_bands(_per_point(), TRUE_RANGE, objects, RIG)


def test_each_band_holds_its_keypoints_and_objects():
    bands = _bands()
    assert [b["band_m"] for b in bands] == [[1.0, 2.0], [2.0, 5.0], [5.0, 10.0], [10.0, 20.0]]
    assert [b["n_points"] for b in bands] == [3, 3, 1, 0]
    assert [b["n_objects"] for b in bands] == [2, 0, 1, 0]


def test_band_medians_are_those_of_its_keypoints():
    near, middle, far, _ = _bands()
    assert near["paper_vs_cahv_median_cm"] == pytest.approx(2.0)  # 1, 3, 2 cm
    assert near["physics_vs_truth_median_cm"] == pytest.approx(1.5)  # 1, 2 cm: the NaN is out
    assert middle["cahv_vs_truth_median_cm"] == pytest.approx(5.0)  # 5, 4, 6 cm
    assert middle["cahv_vs_truth_median_pct"] == pytest.approx(4 / 3)  # 2.5, 1.33, 1.20 %
    assert far["paper_vs_truth_median_cm"] == pytest.approx(9.0)
    assert near["objects_vs_truth_median_pct"] == pytest.approx(2.0)
    assert far["objects_vs_truth_median_pct"] == pytest.approx(0.2)


def test_an_empty_band_is_null_in_strict_json():
    bands = json.loads(json.dumps(_bands(), allow_nan=False))
    empty = bands[3]
    assert empty["n_points"] == 0 and empty["n_objects"] == 0
    medians = [*BAND_FIGURES, "objects_vs_truth_median_pct"]
    assert all(empty[key] is None for key in medians)
    assert bands[1]["objects_vs_truth_median_pct"] is None  # keypoints, but no object
    assert empty["stereo_limit_cm_at_edges"] is not None


def test_stereo_limit_is_z_squared_sigma_d_over_f_b_at_the_band_edges():
    # 0.25 px * Z^2 / (1000 px * 0.2 m): 1 m -> 0.125 cm, 2 m -> 0.5 cm, 20 m -> 50 cm.
    limits = [edge for b in _bands() for edge in b["stereo_limit_cm_at_edges"]]
    assert limits == pytest.approx([0.125, 0.5, 0.5, 3.125, 3.125, 12.5, 12.5, 50.0])
    assert stereo_limit_m(RIG, 10.0, sigma_d_px=1.0) == pytest.approx(0.5)


def test_stereo_limit_is_the_range_step_camera_rig_prints():
    """`rover-vision camera rig` gives the range step of one pixel of disparity: the limit at
    sigma_d = 1 px, for the real Pragyan rig."""
    files = [str(ISRO / f"ch3_nav_{side}_cahv.txt") for side in ("left", "right")]
    result = CliRunner().invoke(app, ["camera", "rig", *files, "--units", "mm"])
    assert result.exit_code == 0, result.output
    step = re.search(r"range step at 10 m\D+([\d.]+) cm", result.output)
    rig = StereoRig(*(read_model(f, units="mm") for f in files))
    assert float(step[1]) == pytest.approx(100 * stereo_limit_m(rig, 10.0, 1.0), abs=0.005)


def test_the_paper_band_keeps_both_edges_and_the_range_bands_share_none():
    distance = np.array([1.0, 2.0, 10.0])
    assert in_band(distance, BAND_M).tolist() == [True, True, True]
    assert in_band(distance, (1.0, 2.0), half_open=True).tolist() == [True, False, False]
    points = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.5], [0.0, 0.0, NAN]])
    assert distance_errors(points + 0.01, points, np.zeros(3)).size == 1
