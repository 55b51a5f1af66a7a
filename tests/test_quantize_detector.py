"""The detector's int8 flight build: it loads as a detector, keeps the float head, and finds
what the float model finds."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="quantizing needs the [train] extra")
from onnx import numpy_helper

from roverpipeline.synth.generate import SynthOptions
from roverpipeline.training.quantize_detector import (
    calibration_files,
    head_float_nodes,
    quantize_detector,
)
from rovervision.detect import Detector
from rovervision.enhance import clahe
from rovervision.onnx_session import file_sha256
from rovervision.shipped import DETECTOR, shipped_model


@pytest.fixture(scope="module")
def drop(synth_drop):
    # the frames tests/test_distance_stages.py renders: once a session for both
    return synth_drop(SynthOptions(sites=1, frames=2, seed=4))


@pytest.fixture(scope="module")
def int8(drop, tmp_path_factory):
    out = tmp_path_factory.mktemp("int8") / "detector-int8.onnx"
    report = quantize_detector(shipped_model(DETECTOR), [drop / "yolo" / "images"], out, count=4)
    return out, report


def _iou(a, b) -> float:
    x0, y0 = max(a[0], b[0]), max(a[1], b[1])
    x1, y1 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x1 - x0) * max(0.0, y1 - y0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def test_int8_build_is_a_detector_with_the_source_metadata(int8):
    out, report = int8
    source = Detector(shipped_model(DETECTOR))
    built = Detector(out)
    assert built.classes == source.classes and built.input_size == source.input_size
    meta = built.session.get_modelmeta().custom_metadata_map
    assert meta["quantized_from"] == source.sha256 == report.source_sha256
    assert report.out_sha256 == built.sha256 and report.calibration_images == 4
    assert out.stat().st_size < 0.4 * shipped_model(DETECTOR).stat().st_size  # int8 weights


def test_convolutions_are_int8_and_the_head_decode_float(int8):
    out, _ = int8
    graph = onnx.load(str(out)).graph
    quantized_inputs = {n.output[0] for n in graph.node if n.op_type == "DequantizeLinear"}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    fed_int8 = [n for n in convs if n.input[0] in quantized_inputs]
    assert len(fed_int8) > 0.8 * len(convs)
    decode = [
        n
        for n in graph.node
        if n.name.startswith("/model.23/dfl/") or n.output[0] == graph.output[0].name
    ]
    assert len(decode) >= 2
    for node in decode:  # box distributions and the output read float tensors
        assert not any(i in quantized_inputs for i in node.input), node.name


def test_int8_finds_what_the_float_model_finds(int8, drop):
    out, _ = int8
    frames = sorted((drop / "nav" / "data" / "calibrated").rglob("*.png"))[:2]
    images = [clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)) for p in frames]
    source, built = Detector(shipped_model(DETECTOR)), Detector(out)
    confident = found = 0
    for reference, candidates in zip(source.detect(images), built.detect(images), strict=True):
        for d in reference:
            if d.score < 0.4:
                continue
            confident += 1
            found += any(c.cls == d.cls and _iou(c.box, d.box) > 0.7 for c in candidates)
    assert confident >= 5 and found >= 0.8 * confident


def test_head_nodes_are_found_by_name_and_other_models_refused(tmp_path):
    prepared = onnx.load(str(shipped_model(DETECTOR)))
    names = head_float_nodes(prepared, shipped_model(DETECTOR))
    assert any(n.startswith("/model.23/dfl/") for n in names)
    assert sum(n.startswith("/model.23/cv") for n in names) == 6  # the branches' last convs
    other = onnx.load(str(shipped_model("distance-paper.onnx")))
    with pytest.raises(ValueError, match="distance-paper.onnx: not an Ultralytics YOLO export"):
        head_float_nodes(other, shipped_model("distance-paper.onnx"))


def test_calibration_needs_images_and_draws_the_same_ones(tmp_path, drop):
    with pytest.raises(FileNotFoundError, match="no calibration images"):
        calibration_files([tmp_path], 4, 0)
    held_out = tmp_path / "images" / "test"
    held_out.mkdir(parents=True)
    shutil.copy(next((drop / "yolo" / "images").rglob("*.png")), held_out / "a.png")
    with pytest.raises(ValueError, match="a.png: a test image"):
        calibration_files([tmp_path / "images"], 4, 0)
    folder = [drop / "yolo" / "images"]
    first, again = calibration_files(folder, 3, 0), calibration_files(folder, 3, 0)
    assert first == again and len(set(first)) == 3
    assert all(np.asarray(cv2.imread(str(p), 0)).ndim == 2 for p in first)


def test_an_export_on_three_grey_channels_is_rewritten_before_quantizing(drop, tmp_path):
    """An export from before the graph rewrites (three input channels) is folded to grey
    first, and calibrated on what the folded graph takes."""
    model = onnx.load(str(shipped_model(DETECTOR)))
    graph = model.graph
    first = next(n for n in graph.node if graph.input[0].name in n.input)
    weights = next(i for i in graph.initializer if i.name == first.input[1])
    spread = np.repeat(numpy_helper.to_array(weights) / 3, 3, axis=1)  # three equal planes
    weights.CopyFrom(numpy_helper.from_array(spread.astype(np.float32), weights.name))
    graph.input[0].type.tensor_type.shape.dim[1].dim_value = 3
    three = tmp_path / "three-channels.onnx"
    onnx.save(model, three)
    assert Detector(three).channels == 3
    out = tmp_path / "int8.onnx"
    report = quantize_detector(three, [drop / "yolo" / "images"], out, count=2)
    built = Detector(out)
    assert built.channels == 1 and report.source_sha256 == file_sha256(three)
    assert built.session.get_modelmeta().custom_metadata_map["quantized_from"] == file_sha256(three)
