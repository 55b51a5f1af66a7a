"""A trained torch network as an ONNX file carrying rover-vision's metadata, as every
trained model here is exported (torch's TorchScript exporter, opset 17; the dynamo exporter
needs onnxscript, which the environment does not carry)."""

from __future__ import annotations

from pathlib import Path

import onnx
import torch


def export_onnx(
    model: torch.nn.Module,
    example: torch.Tensor,
    out: Path,
    names: tuple[str, str],
    dynamic_axis: str,
    metadata: dict[str, str],
) -> None:
    """Write `model` (traced on `example`) to `out`, its first axis dynamic under the name
    `dynamic_axis`, inputs and outputs named `names`, and `metadata` in the file."""
    input_name, output_name = names
    torch.onnx.export(
        model.eval(),
        (example,),
        str(out),
        input_names=[input_name],
        output_names=[output_name],
        dynamic_axes={input_name: {0: dynamic_axis}, output_name: {0: dynamic_axis}},
        opset_version=17,
        dynamo=False,
    )
    graph = onnx.load(str(out))
    for key, value in metadata.items():
        entry = graph.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(graph, str(out))
