"""Detection scores: COCO mAP through pycocotools, precision/recall at the operating threshold."""

from __future__ import annotations

import math

import pytest

from rovervision.detect import Detection
from rovervision.detection_metrics import TruthBox, score_detections

CLASSES = ("crater", "rock", "artifact")
TRUTH = {
    "a": (TruthBox("rock", (10, 10, 50, 50)), TruthBox("crater", (100, 100, 200, 180))),
    "b": (TruthBox("rock", (300, 300, 340, 330)),),
    "empty": (),
}


def _found(cls, box, score):
    return Detection(cls, score, *box)


def test_perfect_detections_score_one():
    predictions = {
        name: [_found(t.cls, t.box, 0.9) for t in boxes] for name, boxes in TRUTH.items()
    }
    scores = score_detections(TRUTH, predictions, CLASSES, 0.25)
    assert scores["map50"] == pytest.approx(1.0) and scores["map50_95"] == pytest.approx(1.0)
    assert scores["precision"] == 1.0 and scores["recall"] == 1.0
    assert scores["n_truth"] == {"crater": 1, "rock": 2, "artifact": 0}
    assert math.isnan(scores["per_class"]["artifact"]["map50"])  # no truth: not averaged in
    assert set(scores["per_class"]["rock"]) == {"map50", "map50_95", "precision", "recall"}


def test_misses_false_alarms_and_the_threshold():
    predictions = {
        "a": [
            _found("rock", (10, 10, 50, 50), 0.9),
            _found("crater", (100, 100, 200, 180), 0.1),  # right, but under the threshold
            _found("artifact", (400, 400, 450, 450), 0.8),  # a false alarm
        ],
        "b": [],  # the second rock is missed
        "empty": [_found("rock", (0, 0, 20, 20), 0.05)],  # low-score false alarm
    }
    scores = score_detections(TRUTH, predictions, CLASSES, 0.25)
    rock = scores["per_class"]["rock"]
    assert rock["recall"] == 0.5 and rock["precision"] == 1.0
    assert rock["map50"] == pytest.approx(0.5, abs=0.01)  # one of two found, ranked first
    crater = scores["per_class"]["crater"]
    assert crater["map50"] == pytest.approx(1.0) and crater["recall"] == 0.0  # ranked, not kept
    assert scores["per_class"]["artifact"]["precision"] == 0.0
    assert scores["precision"] == pytest.approx(1 / 2) and scores["recall"] == pytest.approx(1 / 3)


def test_a_loose_box_counts_at_iou_half_but_not_at_stricter_ious():
    loose = {"b": [_found("rock", (300, 300, 345, 338), 0.9)], "a": [], "empty": []}
    truth = {"b": TRUTH["b"], "a": (), "empty": ()}
    scores = score_detections(truth, loose, CLASSES, 0.25)
    assert scores["map50"] == pytest.approx(1.0)
    assert 0.2 < scores["map50_95"] < 0.8


def test_predictions_need_a_truth_entry():
    with pytest.raises(ValueError, match="'ghost'"):
        score_detections(TRUTH, {"ghost": []}, CLASSES, 0.25)


def test_a_true_class_the_model_lacks_is_named():
    truth = {"a.png": [TruthBox("lander", (0, 0, 10, 10))]}
    with pytest.raises(ValueError, match="a.png: true class 'lander'"):
        score_detections(truth, {}, CLASSES, 0.25)


def test_size_bands_are_measured_at_the_model_input():
    # a 40x40 rock is medium in its own pixels (1600 px^2) and small at a quarter scale (100)
    truth = {"a": (TruthBox("rock", (0, 0, 40, 40)),), "b": (TruthBox("rock", (0, 0, 40, 40)),)}
    found = {"a": [_found("rock", (0, 0, 40, 40), 0.9)], "b": []}
    own = score_detections(truth, found, CLASSES, 0.25)
    assert own["by_size"]["medium"]["n_truth"] == 2 and own["by_size"]["small"]["n_truth"] == 0
    assert own["by_size"]["medium"]["per_class"]["rock"]["recall"] == 0.5
    scaled = score_detections(truth, found, CLASSES, 0.25, {"a": 0.25, "b": 0.25})
    assert (
        scaled["by_size"]["small"]["n_truth"] == 2 and scaled["by_size"]["medium"]["n_truth"] == 0
    )
    assert scaled["map50"] == pytest.approx(own["map50"])  # banding does not change "all"
    assert math.isnan(scaled["by_size"]["large"]["map50"])  # no truth in the band
    assert scaled["size_bands_px2"]["large"] == [48.0**2, None]


def test_a_band_ignores_truth_and_unmatched_detections_of_other_sizes():
    truth = {
        "a": (TruthBox("rock", (0, 0, 10, 10)), TruthBox("crater", (100, 100, 300, 300))),
        "b": (),
    }
    found = {
        "a": [_found("rock", (0, 0, 10, 10), 0.9), _found("crater", (100, 100, 300, 300), 0.8)],
        "b": [_found("rock", (0, 0, 200, 200), 0.95)],  # a large false alarm, ranked first
    }
    scores = score_detections(truth, found, CLASSES, 0.25)
    small, large = scores["by_size"]["small"], scores["by_size"]["large"]
    assert small["n_truth"] == 1 and small["per_class"]["rock"]["n_truth"] == 1
    assert small["map50"] == pytest.approx(1.0) and small["precision"] == 1.0
    assert large["per_class"]["rock"]["precision"] == 0.0  # the false alarm counts where it is
    assert large["per_class"]["crater"]["map50"] == pytest.approx(1.0)
    assert scores["per_class"]["rock"]["map50"] < 1.0  # and in "all"
