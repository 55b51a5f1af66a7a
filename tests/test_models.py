"""Every shipped model is a readable ONNX file with a card that names its sha256."""

from __future__ import annotations

import ast
import hashlib
import re
from pathlib import Path

import pytest

MODELS = Path(__file__).resolve().parents[1] / "models"
onnx = pytest.importorskip("onnx", reason="reading ONNX files needs the [train] extra here")


@pytest.mark.parametrize("path", sorted(MODELS.glob("*.onnx")), ids=lambda p: p.name)
def test_shipped_model_is_valid_and_carded(path):
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    card = path.with_suffix(".md")
    assert card.is_file(), f"{path.name} has no model card"
    assert hashlib.sha256(path.read_bytes()).hexdigest() in card.read_text()
    assert path.stat().st_size < 50e6
    metadata = {p.key: p.value for p in model.metadata_props}
    if path.name.startswith("detector-"):
        assert ast.literal_eval(metadata["names"]) == {0: "crater", 1: "rock", 2: "artifact"}
        size = int(re.match(r"detector-yolo11n-(\d+)", path.name).group(1))
        assert ast.literal_eval(metadata["imgsz"]) == [size, size], "the name says the input size"


PRAGYAN = Path(__file__).resolve().parent / "data" / "realdata"


def _pragyan():
    from rovervision.camera import StereoRig, read_model

    return StereoRig(
        read_model(PRAGYAN / "ch3_nav_left_cahv.txt", units="mm"),
        read_model(PRAGYAN / "ch3_nav_right_cahv.txt", units="mm"),
    )


def test_physics_network_measures_any_point_the_pragyan_rig_sees():
    """Points anywhere 1-10 m ahead, projected exactly by the real rig: within 0.5 cm."""
    import numpy as np

    from rovervision.distance_metrics import distance_errors
    from rovervision.distance_net import DistanceNetwork

    rig = _pragyan()
    network = DistanceNetwork(MODELS / "distance-physics.onnx")
    assert network.rig_id == rig.rig_id
    rng = np.random.default_rng(1)
    origins, directions = rig.left.unproject(rng.uniform(0, 1023, (5000, 2)))
    points = origins + rng.uniform(1.0, 10.0, (5000, 1)) * directions
    predicted = network.predict(rig.left.project(points), rig.right.project(points))
    assert np.median(distance_errors(predicted, points, rig.left.center)) * 100 <= 0.5


# Median error of the paper network on the CAHV-labelled keypoints of seed 4242's pair, as
# measured by this test's own computation with the shipped file (1,478 keypoints, 0.0081 cm,
# IQR 0.0034-0.0189 cm), bounded with a 1.5x margin. The paper's own 2.26 cm would let a
# 280x regression by.
PAPER_NET_MEDIAN_CM = 0.0081
PAPER_NET_MARGIN = 1.5


def test_paper_network_measures_a_scene_it_never_saw(tmp_path):
    """Keypoints of a synthetic pair of another seed, CAHV-labelled: within 1.5x of the
    median measured on it (the paper's figure is 2.26 cm)."""
    import cv2
    import numpy as np

    from roverpipeline.synth.generate import SynthOptions, generate
    from rovervision.distance_metrics import distance_errors
    from rovervision.distance_net import DistanceNetwork
    from rovervision.enhance import clahe
    from rovervision.training_set import label_pair

    rig = _pragyan()
    generate(tmp_path, SynthOptions(sites=1, frames=1, seed=4242))
    left, right = sorted((tmp_path / "nav" / "data" / "calibrated").rglob("*.png"))
    images = [clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)) for p in (left, right)]
    labelled = label_pair(*images, rig)
    network = DistanceNetwork(MODELS / "distance-paper.onnx")
    assert network.rig_id == rig.rig_id
    predicted = network.predict(labelled.px_left, labelled.px_right)
    errors = distance_errors(predicted, labelled.xyz, rig.left.center)
    assert errors.size > 1000, errors.size  # 1,478 measured
    median_cm = np.median(errors) * 100
    assert median_cm <= PAPER_NET_MEDIAN_CM * PAPER_NET_MARGIN, (
        f"median {median_cm:.3f} cm, over {PAPER_NET_MARGIN}x the measured {PAPER_NET_MEDIAN_CM} cm"
    )


@pytest.mark.parametrize(
    "path", sorted(MODELS.glob("detector-*.eval-*.json")), ids=lambda p: p.name
)
def test_detector_scores_are_shipped_and_quoted_by_the_card(path):
    import json

    scores = json.loads(path.read_text())
    assert {"map50", "map50_95", "precision", "recall", "per_class"} <= set(scores)
    assert set(scores["per_class"]) == {"crater", "rock", "artifact"}
    card = (MODELS / (path.name.split(".eval-")[0] + ".md")).read_text()
    assert f"{scores['map50']:.3f}" in card and scores["model_sha256"] in card
    assert "/tmp" not in path.read_text() and "/work" not in path.read_text()


@pytest.mark.parametrize("path", sorted(MODELS.glob("*.pt")), ids=lambda p: p.name)
def test_shipped_weights_name_no_folder_of_the_training_machine(path):
    data = path.read_bytes()
    assert b"/tmp/" not in data and b"/work/" not in data and b"/root/" not in data
