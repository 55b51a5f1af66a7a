"""The shipped detector's accuracy, bounded at what it was measured to score on the images
these tests run: the boxes of a rendered pair (its truth) and, where the Chang'e valid split
is on this machine, a few of its images. Scored as `rover-vision eval-detector` scores:
training/eval_detector.py's functions, mAP50 over every detection and recall at the
operating threshold (0.25)."""

from __future__ import annotations

from pathlib import Path

import pytest

from roverpipeline.synth.generate import SynthOptions
from roverpipeline.training.eval_detector import coco_images, evaluate_model, synth_images
from rovervision.shipped import DETECTOR, shipped_model

CHANGE_VALID = (
    Path(__file__).resolve().parents[2] / "shared/realdata/chandai_lunar_scene_coco/valid"
)
CHANGE_IMAGES = 20  # the first 20 of the split's 99: 63 boxes, 2-3 s here

# Measured 2026-12-24 with models/detector-yolo11n-480.onnx; each bound is the measured
# figure less an absolute margin of 0.08 (a few images: a margin of a ratio of the error,
# 1.5x of 1 - mAP50, would let mAP50 fall below 0.1 and pass).
MARGIN = 0.08
SYNTH_MAP50, SYNTH_RECALL = 0.278, 0.432  # seed 4's pair: 2 images, 74 boxes
CHANGE_MAP50, CHANGE_RECALL = 0.484, 0.397  # first 20 Chang'e valid images


@pytest.fixture(scope="module")
def drop(synth_drop):
    # seed 4's pair, as tests/test_perceive.py's and tests/test_match.py's: rendered once a
    # session; its one site is in the train split of its YOLO export
    return synth_drop(SynthOptions(sites=1, frames=1, seed=4))


def _check(scores, map50, recall):
    assert scores["map50"] >= map50 - MARGIN, (
        f"mAP50 {scores['map50']:.3f}, under the measured {map50} less {MARGIN}"
    )
    assert scores["recall"] >= recall - MARGIN, (
        f"recall {scores['recall']:.3f}, under the measured {recall} less {MARGIN}"
    )


def test_shipped_detector_finds_the_truth_boxes_of_a_rendered_pair(drop):
    images = synth_images(drop, "train")
    assert len(images) == 2 and sum(len(i.truth) for i in images) == 74
    scores = evaluate_model(shipped_model(DETECTOR), images, threads=1)
    _check(scores, SYNTH_MAP50, SYNTH_RECALL)


@pytest.mark.skipif(not CHANGE_VALID.is_dir(), reason=f"no Chang'e valid split at {CHANGE_VALID}")
def test_shipped_detector_scores_on_the_change_valid_split():
    images = coco_images(CHANGE_VALID)[:CHANGE_IMAGES]
    scores = evaluate_model(shipped_model(DETECTOR), images, threads=1)
    _check(scores, CHANGE_MAP50, CHANGE_RECALL)
