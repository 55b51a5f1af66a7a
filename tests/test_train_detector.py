"""A tiny detector training run completes offline, on both cores, and exports an ONNX model
carrying its classes and input size. (Slow: one real Ultralytics epoch.)"""

from __future__ import annotations

import ast

import pytest

from rovervision.synth.generate import SynthOptions, generate
from tasks.train_detector import DetectorTrainConfig, train

pytest.importorskip("ultralytics", reason="training needs the [train] extra")
onnx = pytest.importorskip("onnx")


@pytest.mark.slow
def test_tiny_training_run_offline(tmp_path):
    generate(
        tmp_path / "drop",
        SynthOptions(
            sites=2, frames=1, seed=3, size=(128, 128), val_fraction=0.5, test_fraction=0.0
        ),
    )
    data = tmp_path / "drop" / "yolo" / "data.yaml"
    conf = DetectorTrainConfig(imgsz=64, epochs=1, batch=2, threads=2)
    result = train(conf, data, tmp_path / "run", deny_network=True)
    assert result.network_attempts == []
    assert result.torch_threads == 2  # Ultralytics alone would have used one
    assert result.weights.is_file() and result.onnx.is_file()
    model = onnx.load(str(result.onnx))
    metadata = {p.key: p.value for p in model.metadata_props}
    assert ast.literal_eval(metadata["names"]) == {0: "crater", 1: "rock", 2: "artifact"}
    assert ast.literal_eval(metadata["imgsz"]) == [64, 64]
    assert {"metrics/mAP50(B)", "metrics/mAP50-95(B)"} <= set(result.metrics)
    args = (tmp_path / "run" / "run" / "args.yaml").read_text()
    assert "model: yolo11n.yaml" in args  # built from its yaml: no pretrained weights
