"""The onboard path on one pair: `perceive_pair` in the core and `rover-vision perceive`."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.synth.generate import SynthOptions
from rovervision.camera import StereoRig, read_model
from rovervision.detect import STEP_INFERENCE, Detector
from rovervision.match import STEP_SIFT
from rovervision.perceive import STEP_CLAHE, perceive_pair
from rovervision.shipped import DETECTOR, shipped_model


@pytest.fixture(scope="module")
def drop(synth_drop):
    # seed 4's frame, as tests/test_match.py's: rendered once a session for all of them
    root = synth_drop(SynthOptions(sites=1, frames=1, seed=4))
    left, right = sorted((root / "nav" / "data" / "calibrated").rglob("*.png"))
    calibration = root / "nav" / "calibration"
    return (
        left,
        right,
        calibration / "ch3_nav_left_cahv.txt",
        calibration / "ch3_nav_right_cahv.txt",
    )


# Measured on seed 4's pair with the shipped detector and CAHV (2026-12-24): 27 left boxes,
# 14 objects, 11 of them tied to a truth object (box IoU >= 0.5); their median range error
# 0.39 % (max 2.5 %). Bounds: at least 11 objects (3 fewer than measured) and 9 tied, and a
# median error under 1.5x the measured one.
MEASURED_OBJECTS = 14
MEASURED_TIED = 11
MEASURED_MEDIAN_RANGE_ERROR = 0.0039
OBJECTS_MARGIN = 3
TIED_MARGIN = 2
RANGE_ERROR_MARGIN = 1.5
CLI_MEDIAN_RANGE_ERROR = 0.0027  # `rover-vision perceive --json` on the same pair


def _iou(a, b):
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(w, 0) * max(h, 0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _range_errors(objects, left, truth_file):
    """The relative range error of each object tied to the truth object whose left box
    overlaps its own most (IoU >= 0.5), against that object's true median range."""
    truth = [
        o
        for o in pq.read_table(truth_file).to_pylist()
        if o["left_product"] == left.stem and o["left_x0"] is not None and o["left_median_range_m"]
    ]
    boxes = [(o["left_x0"], o["left_y0"], o["left_x1"] + 1, o["left_y1"] + 1) for o in truth]
    errors = []
    for found in objects:
        overlaps = [_iou(found.box_left, box) for box in boxes]
        best = int(np.argmax(overlaps))
        if overlaps[best] >= 0.5:
            true = truth[best]["left_median_range_m"]
            errors.append(abs(found.range_m - true) / true)
    return np.array(errors)


def test_the_chain_reports_each_stage(drop):
    left, right, left_model, right_model = drop
    rig = StereoRig(read_model(left_model, units="mm"), read_model(right_model, units="mm"))
    images = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (left, right)]
    result = perceive_pair(*images, rig, Detector(shipped_model(DETECTOR)))
    assert set(result.milliseconds) == {"enhance", "detect", "match", "triangulate", "pair"}
    stages = sum(v for k, v in result.milliseconds.items() if k != "pair")
    assert result.milliseconds["pair"] == pytest.approx(stages)
    # each stage is the sum of its steps; one CLAHE per image, one detector call for both
    for stage in ("enhance", "detect", "match", "triangulate"):
        steps = [t.ms for s, t in result.steps.items() if s.startswith(f"{stage}:")]
        assert steps and result.milliseconds[stage] == pytest.approx(sum(steps))
    assert result.steps[STEP_CLAHE].calls == 2 and result.steps[STEP_INFERENCE].calls == 1
    assert result.steps[STEP_SIFT].calls >= len(result.objects)
    found = len(result.detections[0])
    assert len(result.objects) + sum(result.rejected.values()) == found
    for o in result.objects:
        assert o.method == "cahv" and o.n_keypoints >= 4 and o.range_m > 0
    assert len(result.objects) >= MEASURED_OBJECTS - OBJECTS_MARGIN, (
        f"{len(result.objects)} objects of {found} left boxes (measured {MEASURED_OBJECTS})"
    )
    root = next(p for p in left.parents if (p / "truth").is_dir())
    errors = _range_errors(result.objects, left, root / "truth" / "objects.parquet")
    assert errors.size >= MEASURED_TIED - TIED_MARGIN, (
        f"{errors.size} objects tied to the truth (measured {MEASURED_TIED})"
    )
    bound = MEASURED_MEDIAN_RANGE_ERROR * RANGE_ERROR_MARGIN
    assert np.median(errors) <= bound, (
        f"median range error {np.median(errors):.2%} over {bound:.2%} "
        f"(measured {MEASURED_MEDIAN_RANGE_ERROR:.2%})"
    )


def test_cli_prints_json_and_names_bad_input(drop, tmp_path):
    left, right, left_model, right_model = drop
    args = ["perceive", str(left), str(right), "--rig", str(left_model), str(right_model)]
    result = CliRunner().invoke(app, [*args, "--units", "mm", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert set(out) == {"objects", "rejected", "milliseconds"}
    assert {o["method"] for o in out["objects"]} <= {"network"}  # the shipped network for Pragyan
    # measured (2026-12-24, the command's detector and network): 14 objects, 11 tied to the
    # truth, median range error 0.27 % (max 4.6 %); bounded as in the test above
    assert len(out["objects"]) >= MEASURED_OBJECTS - OBJECTS_MARGIN, len(out["objects"])
    found = [SimpleNamespace(**o) for o in out["objects"]]
    root = next(p for p in left.parents if (p / "truth").is_dir())
    errors = _range_errors(found, left, root / "truth" / "objects.parquet")
    assert errors.size >= MEASURED_TIED - TIED_MARGIN, errors.size
    bound = CLI_MEDIAN_RANGE_ERROR * RANGE_ERROR_MARGIN
    assert np.median(errors) <= bound, f"median range error {np.median(errors):.2%} > {bound:.2%}"
    cahv = CliRunner().invoke(app, [*args, "--units", "mm", "--json", "--method", "cahv"])
    assert {o["method"] for o in json.loads(cahv.output)["objects"]} <= {"cahv"}
    table = CliRunner().invoke(app, [*args, "--units", "mm"], terminal_width=150)
    assert (
        table.exit_code == 0
        and "objects (rig frame" in table.output
        and "ms: enhance" in table.output
    )
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.imread(str(left), cv2.IMREAD_UNCHANGED)[:512, :512])
    bad = CliRunner().invoke(
        app,
        [
            "perceive",
            str(small),
            str(right),
            "--rig",
            str(left_model),
            str(right_model),
            "--units",
            "mm",
        ],
        terminal_width=200,
    )
    assert bad.exit_code == 2 and "small.png" in bad.output and "1024x1024" in bad.output
    wrong_units = CliRunner().invoke(app, [*args, "--units", "km"])
    assert wrong_units.exit_code == 2


FEED_PAIR = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "m2020_raw_api_pair"
FEED_STEM = "NRF_1280_0780577966_409ECM_N0600186NCAM00301_01_295J"


def test_perceive_takes_the_feeds_json_as_the_rig():
    """A real Mars 2020 pair as the raw-image feed gives it: each image's JSON holds its
    CAHVORE model, which --rig reads as ingest does (as the model ingest records)."""
    if not FEED_PAIR.is_dir():
        pytest.skip("the real Mars 2020 pair is in the project's shared folder, absent here")
    left, right = (FEED_PAIR / f"N{side}F{FEED_STEM[3:]}" for side in "LR")
    args = ["perceive", f"{left}.png", f"{right}.png", "--rig", f"{left}.json", f"{right}.json"]
    result = CliRunner().invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    objects = json.loads(result.stdout)["objects"]
    assert objects and all(1.0 < o["range_m"] < 20.0 for o in objects)
    assert {o["method"] for o in objects} == {"cahv"}  # no network serves this rig
    not_a_label = CliRunner().invoke(app, [*args[:4], f"{left}.png", f"{right}.json"])
    assert not_a_label.exit_code == 2
