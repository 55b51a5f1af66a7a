"""The detector's inference path: letterbox, decode, class-wise NMS, batching, metadata."""

from __future__ import annotations

import importlib.util
import os

import cv2
import numpy as np
import pytest

from roverpipeline.synth.generate import SynthOptions
from rovervision.detect import (
    NMS_IOU,
    STEP_DECODE,
    STEP_INFERENCE,
    STEP_PREPROCESS,
    Detector,
    DetectorConfig,
    decode,
    letterbox,
    to_grey8,
)
from rovervision.shipped import DETECTOR, MODELS_ENV, models_dir, shipped_model

CLASSES = ("crater", "rock", "artifact")


@pytest.fixture(scope="module")
def model():
    return shipped_model(DETECTOR)


@pytest.fixture(scope="module")
def frames(synth_drop):
    """A synthetic stereo pair at the real frame size (1024 x 1024)."""
    # seed 4's frame, as tests/test_match.py's: rendered once a session for all of them
    root = synth_drop(SynthOptions(sites=1, frames=1, seed=4))
    left, right = sorted((root / "nav" / "data" / "calibrated").rglob("*.png"))
    return [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in (left, right)]


def test_letterbox_fits_and_maps_boxes_back():
    image = np.full((300, 432), 7, np.uint8)
    canvas, fit = letterbox(image, 480)
    assert canvas.shape == (480, 480)
    assert fit.gain_x == pytest.approx(480 / 432)  # 432 columns became exactly 480
    assert fit.pad_x == 0 and fit.pad_y == round((480 - 333) / 2 - 0.1)
    assert (canvas[: int(fit.pad_y)] == 114).all() and (canvas[int(fit.pad_y) + 5] == 7).all()
    box = np.array([[10.0, 20.0, 110.0, 220.0]])
    inside = box.copy()
    inside[:, [0, 2]] = inside[:, [0, 2]] * fit.gain_x + fit.pad_x
    inside[:, [1, 3]] = inside[:, [1, 3]] * fit.gain_y + fit.pad_y
    np.testing.assert_allclose(fit.to_image(inside, 432, 300), box, atol=1e-9)
    # the 300 rows became 333 (not 333.3): the image's own edges map back onto its edges
    edges = np.array([[0.0, fit.pad_y, 480.0, fit.pad_y + 333]])
    np.testing.assert_allclose(fit.to_image(edges, 432, 300), [[0, 0, 432, 300]], atol=1e-9)
    beyond = np.array([[-5.0, -5.0, 600.0, 600.0]])
    np.testing.assert_allclose(fit.to_image(beyond, 432, 300), [[0, 0, 432, 300]])


def test_a_sliver_of_an_image_still_fits():
    canvas, fit = letterbox(np.zeros((1, 1000), np.uint8), 480)
    assert canvas.shape == (480, 480) and fit.gain_y == 1.0


def _raw(anchors: list[tuple[float, float, float, float, int, float]], n: int = 50) -> np.ndarray:
    """A model output (4 + 3, n) with the given (cx, cy, w, h, class, score) anchors."""
    out = np.zeros((7, n), np.float32)
    for i, (cx, cy, w, h, cls, score) in enumerate(anchors):
        out[:4, i] = (cx, cy, w, h)
        out[4 + cls, i] = score
    return out


def test_decode_suppresses_within_a_class_only():
    out = _raw(
        [
            (100, 100, 40, 40, 1, 0.9),  # rock
            (102, 101, 40, 40, 1, 0.8),  # the same rock again: suppressed
            (101, 100, 40, 40, 0, 0.7),  # a crater in the same place: kept
            (300, 300, 20, 20, 2, 0.2),  # below the threshold
        ]
    )
    boxes, scores, classes = decode(out, CLASSES, DetectorConfig(score_threshold=0.25))
    np.testing.assert_allclose(scores, [0.9, 0.7], rtol=1e-6)
    assert classes.tolist() == [1, 0]
    np.testing.assert_allclose(boxes[0], [80, 80, 120, 120])
    boxes, scores, _ = decode(out, CLASSES, DetectorConfig(score_threshold=0.1, max_detections=2))
    assert len(scores) == 2 and scores.min() >= 0.7  # the cap keeps the best
    empty = decode(np.zeros((7, 10), np.float32), CLASSES, DetectorConfig())
    assert empty[0].shape == (0, 4)
    with pytest.raises(ValueError, match="expected 4 \\+ 3 classes"):
        decode(np.zeros((9, 10), np.float32), CLASSES, DetectorConfig())


def test_grey_conversion_takes_what_archives_hold():
    grey = np.arange(256, dtype=np.uint8).reshape(16, 16)
    assert to_grey8(grey) is grey
    np.testing.assert_array_equal(to_grey8(grey.astype(np.uint16) << 8), grey)
    np.testing.assert_array_equal(to_grey8(np.dstack([grey] * 3)), grey)
    with pytest.raises(ValueError, match="8- or 16-bit"):
        to_grey8(grey.astype(np.float32))


def test_detector_reads_classes_and_size_from_the_model(model):
    detector = Detector(model)
    assert detector.classes == CLASSES
    assert detector.input_size == 480
    assert len(detector.sha256) == 64


def test_a_pair_in_one_batch_equals_each_image_alone(model, frames):
    detector = Detector(model, DetectorConfig(score_threshold=0.05))
    together = detector.detect(frames)
    alone = [detector.detect([frame])[0] for frame in frames]
    assert len(together) == 2 and sum(map(len, together)) > 0
    for a, b in zip(together, alone, strict=True):
        assert [d.cls for d in a] == [d.cls for d in b]
        np.testing.assert_allclose([d.box for d in a], [d.box for d in b], atol=1e-3)
    for detection in together[0]:
        assert 0 <= detection.x0 < detection.x1 <= 1024 and 0 <= detection.y0 < detection.y1 <= 1024
        assert detection.cls in CLASSES and 0.05 <= detection.score <= 1
    assert detector.detect([]) == []


def test_detect_tells_its_steps_and_runs_the_pair_in_one_call(model, frames):
    """The onboard profile's steps: one onnxruntime call for both images, one decode each;
    being told them changes no detection."""
    detector = Detector(model)
    steps = []
    told = detector.detect(frames, lap=steps.append)
    assert steps == [STEP_PREPROCESS, STEP_INFERENCE, STEP_DECODE, STEP_DECODE]
    assert told == detector.detect(frames)


@pytest.mark.skipif(importlib.util.find_spec("onnx") is None, reason="needs the onnx package")
def test_a_fixed_batch_model_takes_any_number_of_images(model, frames, tmp_path):
    import onnx

    graph = onnx.load(model)
    for value in (*graph.graph.input, *graph.graph.output):
        value.type.tensor_type.shape.dim[0].dim_value = 2
    onnx.save(graph, tmp_path / "batch2.onnx")
    fixed = Detector(tmp_path / "batch2.onnx", DetectorConfig(score_threshold=0.05))
    assert fixed.max_batch == 2
    images = [frames[0], frames[1], frames[0]]
    got = fixed.detect(images)
    want = Detector(model, DetectorConfig(score_threshold=0.05)).detect(images)
    assert len(got) == 3 and sum(map(len, got)) > 0
    for a, b in zip(got, want, strict=True):
        assert [d.cls for d in a] == [d.cls for d in b]
        np.testing.assert_allclose([d.box for d in a], [d.box for d in b], atol=1e-3)


def test_thread_count_is_the_sessions(model):
    detector = Detector(model, DetectorConfig(threads=2))
    assert detector.session.get_session_options().intra_op_num_threads == 2


@pytest.mark.skipif(
    importlib.util.find_spec("ultralytics") is None, reason="needs the [train] extra"
)
@pytest.mark.parametrize("name", [DETECTOR, "detector-yolo11n-640.onnx"])
def test_same_boxes_as_ultralytics_own_predictor(name, frames):
    """Our ONNX path (rewritten graph, letterbox, decoding, NMS) against Ultralytics running
    the PyTorch weights the ONNX file was exported from, for each shipped float model."""
    os.environ.setdefault("YOLO_OFFLINE", "1")
    from ultralytics import YOLO

    model = shipped_model(name)
    detector = Detector(model, DetectorConfig(score_threshold=0.1))
    ours = detector.detect(frames[:1])[0]
    theirs = YOLO(str(model.with_suffix(".pt")), task="detect").predict(
        cv2.cvtColor(frames[0], cv2.COLOR_GRAY2BGR),
        imgsz=detector.input_size,
        conf=0.1,
        iou=NMS_IOU,
        device="cpu",
        verbose=False,
    )[0]
    assert len(ours) == len(theirs.boxes) > 0
    np.testing.assert_allclose([d.box for d in ours], theirs.boxes.xyxy.numpy(), atol=0.05)
    np.testing.assert_allclose([d.score for d in ours], theirs.boxes.conf.numpy(), atol=1e-5)


@pytest.mark.skipif(
    importlib.util.find_spec("ultralytics") is None, reason="needs the [train] extra"
)
@pytest.mark.parametrize("shape", [(300, 432), (701, 1011), (960, 1280), (1024, 1024)])
def test_letterbox_and_box_mapping_match_ultralytics(shape):
    """Ultralytics' square letterbox and its scale_boxes, on sizes whose sides round apart."""
    from ultralytics.data.augment import LetterBox
    from ultralytics.utils.ops import scale_boxes

    rng = np.random.default_rng(3)
    image = rng.integers(0, 255, shape, np.uint8)
    ours, fit = letterbox(image, 480)
    theirs = LetterBox((480, 480), auto=False)(image=cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    np.testing.assert_array_equal(ours, theirs[..., 0])
    boxes = np.array([[0.0, 0.0, 480.0, 480.0], [101.5, 77.25, 333.0, 402.75]])
    want = scale_boxes((480, 480), boxes.copy(), shape)
    np.testing.assert_allclose(fit.to_image(boxes, shape[1], shape[0]), want, atol=1e-9)


def test_bad_model_files_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        Detector(tmp_path / "missing.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.onnx: onnxruntime cannot load it"):
        Detector(junk)


def _identity_model(path, channels: int, metadata: dict[str, str]):
    """An ONNX file that is no detector: its input passed through, with the given metadata."""
    import onnx
    from onnx import TensorProto, helper

    shape = [1, channels, 8, 8]
    graph = helper.make_graph(
        [helper.make_node("Identity", ["images"], ["output0"])],
        path.stem,
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, shape)],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, shape)],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    helper.set_model_props(model, metadata)
    onnx.save(model, path)
    return path


@pytest.mark.skipif(importlib.util.find_spec("onnx") is None, reason="needs the onnx package")
def test_a_model_without_yolo_metadata_is_refused(tmp_path):
    plain = _identity_model(tmp_path / "plain.onnx", 3, {})
    with pytest.raises(ValueError, match="plain.onnx: not a YOLO detector export"):
        Detector(plain)


@pytest.mark.skipif(importlib.util.find_spec("onnx") is None, reason="needs the onnx package")
def test_a_model_that_takes_neither_grey_nor_three_channels_is_refused(tmp_path):
    two = _identity_model(tmp_path / "two.onnx", 2, {"names": "{0: 'rock'}", "imgsz": "[8, 8]"})
    with pytest.raises(ValueError, match="two.onnx: input has 2 channels"):
        Detector(two)


def test_models_folder_can_be_moved(tmp_path, monkeypatch):
    monkeypatch.setenv(MODELS_ENV, str(tmp_path))
    assert models_dir() == tmp_path
    with pytest.raises(FileNotFoundError, match=f"set {MODELS_ENV}"):
        shipped_model(DETECTOR)
