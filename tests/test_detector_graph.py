"""The detector graph rewritten for onnxruntime (grey input, box decoding on the last axis)
gives the same outputs, once."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest

onnx = pytest.importorskip("onnx", reason="rewriting ONNX graphs needs the [train] extra")
from onnx import TensorProto, helper, numpy_helper

from roverpipeline.training.detector_graph import fold_grey_input, rewrite_dfl_softmax
from rovervision.shipped import DETECTOR, DETECTOR_FLIGHT, shipped_model

ANCHORS = 300


def _dfl_head() -> onnx.ModelProto:
    """A YOLO head's box decoding as Ultralytics exports it: (b, 64, A) distributions ->
    (b, 4, 16, A) -> bins on axis 1 -> softmax -> 1x1 conv with the bin values -> (b, 4, A)."""
    nodes = [
        helper.make_node("Reshape", ["x", "split"], ["bins"]),
        helper.make_node("Transpose", ["bins"], ["moved"], perm=[0, 2, 1, 3]),
        helper.make_node("Softmax", ["moved"], ["p"], axis=1),
        helper.make_node("Conv", ["p", "w"], ["expected"], kernel_shape=[1, 1]),
        helper.make_node("Reshape", ["expected", "sides"], ["y"]),
    ]
    initializers = [
        numpy_helper.from_array(np.array([2, 4, 16, ANCHORS], np.int64), "split"),
        numpy_helper.from_array(np.array([2, 4, ANCHORS], np.int64), "sides"),
        numpy_helper.from_array(np.arange(16, dtype=np.float32).reshape(1, 16, 1, 1), "w"),
    ]
    graph = helper.make_graph(
        nodes,
        "dfl",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, 64, ANCHORS])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 4, ANCHORS])],
        initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    return model


def _run(model: onnx.ModelProto, x: np.ndarray, name: str = "x") -> np.ndarray:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, {name: x})[0]


def _stem(group: int = 1) -> onnx.ModelProto:
    """A network's first layer: a 3x3 convolution (with bias) of a 3-channel image."""
    rng = np.random.default_rng(1)
    graph = helper.make_graph(
        [
            helper.make_node(
                "Conv", ["images", "w", "b"], ["c"], kernel_shape=[3, 3], pads=[1] * 4, group=group
            ),
            helper.make_node("Sigmoid", ["c"], ["y"]),
        ],
        "stem",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, ["batch", 3, 16, 16])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", 6, 16, 16])],
        [
            numpy_helper.from_array(rng.normal(size=(6, 3 // group, 3, 3)).astype(np.float32), "w"),
            numpy_helper.from_array(rng.normal(size=6).astype(np.float32), "b"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    return model


def _off_last_axis_softmaxes(model: onnx.ModelProto) -> list[str]:
    return [
        node.name
        for node in model.graph.node
        if node.op_type == "Softmax"
        and any(a.name == "axis" and a.i not in (-1, 3) for a in node.attribute)
    ]


def test_the_rewrite_keeps_the_outputs_and_moves_the_softmax_to_the_last_axis():
    model = _dfl_head()
    x = np.random.default_rng(0).normal(0, 3, (2, 64, ANCHORS)).astype(np.float32)
    before = _run(model, x)
    assert rewrite_dfl_softmax(model) == 1
    onnx.checker.check_model(model)
    assert not _off_last_axis_softmaxes(model)
    assert [n.op_type for n in model.graph.node].count("Conv") == 0
    assert "w" not in {i.name for i in model.graph.initializer}  # the conv's weights are gone
    np.testing.assert_allclose(_run(model, x), before, rtol=1e-5, atol=1e-5)
    assert rewrite_dfl_softmax(model) == 0  # already rewritten: nothing to do


def test_a_softmax_that_is_not_the_box_decoding_is_left_alone():
    model = _dfl_head()
    conv = next(n for n in model.graph.node if n.op_type == "Conv")
    conv.input.append("bias")  # a convolution with a bias is not the DFL's
    model.graph.initializer.append(numpy_helper.from_array(np.zeros(1, np.float32), "bias"))
    assert rewrite_dfl_softmax(model) == 0


def test_a_grey_image_on_one_channel_gives_what_it_gave_on_three():
    model = _stem()
    helper.set_model_props(model, {"channels": "3", "imgsz": "[16, 16]"})
    grey = np.random.default_rng(2).random((2, 1, 16, 16)).astype(np.float32)
    before = _run(model, np.repeat(grey, 3, axis=1), "images")
    assert fold_grey_input(model)
    onnx.checker.check_model(model)
    assert model.graph.input[0].type.tensor_type.shape.dim[1].dim_value == 1
    assert {p.key: p.value for p in model.metadata_props} == {"channels": "1", "imgsz": "[16, 16]"}
    np.testing.assert_allclose(_run(model, grey, "images"), before, rtol=1e-5, atol=1e-5)
    assert not fold_grey_input(model)  # already one channel


def test_a_grouped_first_convolution_is_not_folded():
    model = _stem(group=3)
    assert not fold_grey_input(model)
    assert model.graph.input[0].type.tensor_type.shape.dim[1].dim_value == 3


@pytest.mark.parametrize("name", [DETECTOR, DETECTOR_FLIGHT])
def test_the_shipped_detectors_are_rewritten(name):
    model = onnx.load(str(shipped_model(name)))
    assert not _off_last_axis_softmaxes(model)
    assert rewrite_dfl_softmax(model) == 0
    assert model.graph.input[0].type.tensor_type.shape.dim[1].dim_value == 1  # grey
    assert {p.key: p.value for p in model.metadata_props}["channels"] == "1"
    assert not fold_grey_input(model)
