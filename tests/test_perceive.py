"""The onboard path on one pair: `perceive_pair` in the core and `rover-vision perceive`."""

from __future__ import annotations

import json

import cv2
import pytest
from typer.testing import CliRunner

from cli.main import app
from rovervision.camera import StereoRig, read_model
from rovervision.detect import Detector
from rovervision.perceive import perceive_pair
from rovervision.shipped import DETECTOR, shipped_model
from synth.generate import SynthOptions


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


def test_the_chain_reports_each_stage(drop):
    left, right, left_model, right_model = drop
    rig = StereoRig(read_model(left_model, units="mm"), read_model(right_model, units="mm"))
    images = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (left, right)]
    result = perceive_pair(*images, rig, Detector(shipped_model(DETECTOR)))
    assert set(result.milliseconds) == {"enhance", "detect", "match", "triangulate", "pair"}
    stages = sum(v for k, v in result.milliseconds.items() if k != "pair")
    assert result.milliseconds["pair"] == pytest.approx(stages)
    found = len(result.detections[0])
    assert len(result.objects) + sum(result.rejected.values()) == found
    for o in result.objects:
        assert o.method == "cahv" and o.n_keypoints >= 4 and o.range_m > 0


def test_cli_prints_json_and_names_bad_input(drop, tmp_path):
    left, right, left_model, right_model = drop
    args = ["perceive", str(left), str(right), "--rig", str(left_model), str(right_model)]
    result = CliRunner().invoke(app, [*args, "--units", "mm", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert set(out) == {"objects", "rejected", "milliseconds"}
    assert {o["method"] for o in out["objects"]} <= {"ann"}  # the shipped network for Pragyan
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
