"""A detector's int8 flight build: onnxruntime static quantization, calibrated on training images.

On one core the float network is most of a stereo pair's time budget; with int8 weights and
activations (QDQ, per-channel weights, activation ranges from MinMax calibration) onnxruntime
runs it on the CPU's integer dot-product units instead. The head's decoding (the box
distribution's softmax, anchors, strides, the class sigmoid, the output concat) stays float:
boxes in input pixels and scores in 0..1 share one output tensor, which a single int8 scale
cannot hold. The calibration images are training images as the detect stage sees them,
already CLAHE-enhanced (a YOLO export's images/train), fed through the Detector's own
preprocessing.
"""

from __future__ import annotations

import random
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import onnx
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from roverpipeline.training.detector_dataset import read_grey
from roverpipeline.training.detector_graph import fold_grey_input, rewrite_dfl_softmax
from rovervision.detect import Detector, to_grey8
from rovervision.onnx_session import file_sha256

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
QUANTIZED_OPS = ("Conv", "Mul", "Sigmoid", "Add", "Concat", "MaxPool", "Resize", "Split")


@dataclass(frozen=True)
class QuantizeReport:
    """What the flight build was made from."""

    source_sha256: str
    out_sha256: str
    calibration_images: int
    float_nodes: int
    size_bytes: int


def head_float_nodes(model: onnx.ModelProto, source: Path) -> list[str]:
    """The detect head's decoding nodes, kept float: every node of the last `/model.N/`
    block except the convolution branches (`cv2`, `cv3`), whose last convolutions (raw box
    distributions and class logits, read by nodes outside the branches) are kept float too."""
    blocks = {
        int(found.group(1))
        for node in model.graph.node
        if (found := re.match(r"/model\.(\d+)/", node.name))
    }
    if not blocks:
        raise ValueError(f"{source}: not an Ultralytics YOLO export (no /model.N/ node names)")
    head = f"/model.{max(blocks)}/"

    def in_branch(name: str) -> bool:
        return name.startswith(head) and name[len(head) :].startswith(("cv2", "cv3"))

    readers: dict[str, list[str]] = {}
    for node in model.graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node.name)
    keep = []
    for node in model.graph.node:
        if not node.name.startswith(head):
            continue
        read_outside = any(
            not in_branch(reader) for out in node.output for reader in readers.get(out, [])
        )
        if not in_branch(node.name) or (node.op_type == "Conv" and read_outside):
            keep.append(node.name)
    return keep


def calibration_files(folders: Sequence[Path], count: int, seed: int) -> list[Path]:
    """`count` images drawn (seeded) from the folders: training images only, so a folder
    holding a test split is refused."""
    files = []
    for folder in map(Path, folders):
        for path in folder.rglob("*"):
            if path.suffix.lower() not in IMAGE_SUFFIXES:
                continue
            if "test" in (folder.name, *path.relative_to(folder).parts):
                raise ValueError(f"{path}: a test image; calibrate on training images only")
            files.append(path)
    files.sort()
    if not files:
        raise FileNotFoundError(f"no calibration images (png/jpg) under {list(map(str, folders))}")
    return random.Random(seed).sample(files, min(count, len(files)))


class _Calibration(CalibrationDataReader):
    """One preprocessed image at a time, as the detect stage feeds the model."""

    def __init__(self, detector: Detector, files: list[Path]) -> None:
        self.detector = detector
        self.files = iter(files)
        self.input_name = detector.session.get_inputs()[0].name

    def get_next(self) -> dict | None:
        path = next(self.files, None)
        if path is None:
            return None
        batch, _ = self.detector.preprocess([to_grey8(read_grey(path))])
        return {self.input_name: batch}


def quantize_detector(
    model: Path, image_folders: Sequence[Path], out: Path, count: int = 96, seed: int = 0
) -> QuantizeReport:
    """Write the int8 build of `model` to `out`, calibrated on `count` images of the folders.

    Its metadata keeps the source's (class names, input size), so the Detector and every
    stage take it unchanged; the source's sha256 is added as `quantized_from`."""
    detector = Detector(model)  # refuses what is not a detector, naming the file
    files = calibration_files(image_folders, count, seed)
    with tempfile.TemporaryDirectory() as work:
        source = onnx.load(str(model))
        fold_grey_input(source)  # an export made before these rewrites existed
        rewrite_dfl_softmax(source)
        rewritten = Path(work) / "source.onnx"
        onnx.save(source, str(rewritten))
        calibrating = Detector(rewritten)  # fed as the rewritten graph takes it (grey)
        prepared = Path(work) / "prepared.onnx"
        quant_pre_process(str(rewritten), str(prepared), skip_symbolic_shape=True)
        float_nodes = head_float_nodes(onnx.load(str(prepared)), model)
        quantized = Path(work) / "int8.onnx"
        quantize_static(
            str(prepared),
            str(quantized),
            _Calibration(calibrating, files),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=list(QUANTIZED_OPS),
            nodes_to_exclude=float_nodes,
            calibrate_method=CalibrationMethod.MinMax,
        )
        built = onnx.load(str(quantized))
    entries = {p.key: p.value for p in built.metadata_props}
    entries["quantized_from"] = detector.sha256
    entries["quantization"] = (
        f"int8 QDQ, per-channel weights, MinMax on {len(files)} training images, head decode float"
    )
    onnx.helper.set_model_props(built, entries)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(built, str(out))
    return QuantizeReport(
        source_sha256=detector.sha256,
        out_sha256=file_sha256(out),
        calibration_images=len(files),
        float_nodes=len(float_nodes),
        size_bytes=out.stat().st_size,
    )
