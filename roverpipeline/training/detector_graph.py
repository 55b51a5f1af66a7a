"""Rewrites of an exported YOLO graph that keep its outputs and make onnxruntime faster.

The detect head's box decoding (DFL) takes a softmax over the 16 bins of each box side on
axis 1 of a (batch, 16, 4, anchors) tensor, then a 1x1 convolution with the bin values.
onnxruntime computes a softmax off the last axis by transposing around it: on one core that
one node took 6.7 ms of a 480 px pair's 55 ms (int8 build). The same numbers come from a
transpose to (batch, 4, anchors, 16), a softmax on the last axis and a product with the bin
vector (a 16x1 matrix: onnxruntime is five times slower with a 1-D one), about 1 ms.

The network is trained on grey images copied to three channels, so its first convolution
sees three equal planes: summing its weights over the input channels gives the same output
from one plane, and the detector feeds, scales and quantizes a third of the data (int8
pair: 47.1 -> 41.3 ms).
"""

from __future__ import annotations

import onnx
from onnx import helper, numpy_helper


def _attribute(node: onnx.NodeProto, name: str, default=None):
    for attribute in node.attribute:
        if attribute.name == name:
            return helper.get_attribute_value(attribute)
    return default


def _set_attribute(node: onnx.NodeProto, name: str, value) -> None:
    kept = [a for a in node.attribute if a.name != name]
    del node.attribute[:]
    node.attribute.extend([*kept, helper.make_attribute(name, value)])


def rewrite_dfl_softmax(model: onnx.ModelProto) -> int:
    """Rewrite, in place, each Transpose(0, 2, 1, 3) -> Softmax(axis 1) -> 1x1 Conv (no
    bias, one output channel) into Transpose(0, 1, 3, 2) -> Softmax(last axis) -> MatMul
    with the convolution's weights as a column. The unit axis moves from second to last,
    which the Reshape that reads it in a YOLO head does not mind. Returns how many it
    rewrote (0 for a graph already rewritten)."""
    graph = model.graph
    producer = {out: node for node in graph.node for out in node.output}
    readers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    initializers = {init.name: init for init in graph.initializer}
    rewritten = 0
    for softmax in [node for node in graph.node if node.op_type == "Softmax"]:
        transpose = producer.get(softmax.input[0])
        after = readers.get(softmax.output[0], [])
        if (
            _attribute(softmax, "axis", -1) != 1
            or transpose is None
            or transpose.op_type != "Transpose"
            or list(_attribute(transpose, "perm", [])) != [0, 2, 1, 3]
            or len(readers.get(transpose.output[0], [])) != 1
            or len(after) != 1
            or after[0].op_type != "Conv"
            or len(after[0].input) != 2
            or after[0].input[1] not in initializers
        ):
            continue
        conv = after[0]
        weights = numpy_helper.to_array(initializers[conv.input[1]])
        if weights.shape[0] != 1 or weights.shape[2:] != (1, 1):
            continue
        _set_attribute(transpose, "perm", [0, 1, 3, 2])
        _set_attribute(softmax, "axis", -1)
        column = numpy_helper.from_array(weights.reshape(-1, 1), conv.input[1] + ".column")
        graph.initializer.append(column)
        product = helper.make_node(
            "MatMul", [softmax.output[0], column.name], list(conv.output), name=conv.name
        )
        graph.node.insert(list(graph.node).index(conv), product)
        graph.node.remove(conv)
        changed = {transpose.output[0], softmax.output[0], *conv.output}
        stale = [info for info in graph.value_info if info.name in changed]
        for info in stale:
            graph.value_info.remove(info)
        if all(conv.input[1] not in node.input for node in graph.node):
            graph.initializer.remove(initializers[conv.input[1]])
        rewritten += 1
    return rewritten


def fold_grey_input(model: onnx.ModelProto) -> bool:
    """Rewrite, in place, a 3-channel input read only by one convolution (no groups) into a
    1-channel input, the convolution's weights summed over their input channels: the same
    outputs when the three channels are equal (grey). False if the graph is not of that
    form (already folded, or another network)."""
    graph = model.graph
    if len(graph.input) != 1:
        return False
    source = graph.input[0]
    dims = source.type.tensor_type.shape.dim
    if len(dims) != 4 or dims[1].dim_value != 3:
        return False
    readers = [node for node in graph.node if source.name in node.input]
    initializers = {init.name: init for init in graph.initializer}
    if len(readers) != 1 or readers[0].op_type != "Conv" or _attribute(readers[0], "group", 1) != 1:
        return False
    conv = readers[0]
    if conv.input[0] != source.name or conv.input[1] not in initializers:
        return False
    if sum(conv.input[1] in node.input for node in graph.node) != 1:
        return False
    weights = numpy_helper.to_array(initializers[conv.input[1]])
    folded = numpy_helper.from_array(weights.sum(axis=1, keepdims=True), conv.input[1])
    graph.initializer.remove(initializers[conv.input[1]])
    graph.initializer.append(folded)
    dims[1].dim_value = 1
    for prop in model.metadata_props:
        if prop.key == "channels":  # Ultralytics records the input's channels
            prop.value = "1"
    return True
