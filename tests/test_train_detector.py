"""A tiny detector training flow completes offline, on both cores, exports an ONNX model
carrying its classes and input size that the onnxruntime detector runs in batches, and
scores it on held-out sites; a failed run says why and where its log is. (Slow: one real
Ultralytics epoch.)"""

from __future__ import annotations

import ast
import json

import cv2
import numpy as np
import pytest

from roverpipeline.synth.generate import SynthOptions
from roverpipeline.training.train_detector import DetectorTrainConfig
from rovervision.detect import Detector, DetectorConfig

pytest.importorskip("ultralytics", reason="training needs the [train] extra")
onnx = pytest.importorskip("onnx")


@pytest.mark.slow
@pytest.mark.long
def test_tiny_training_flow_offline(prefect_server, synth_drop, tmp_path):
    from dataclasses import asdict

    from roverpipeline.flows.train_detector import train_detector

    drop = synth_drop(
        SynthOptions(
            sites=3, frames=1, seed=3, size=(128, 128), val_fraction=0.34, test_fraction=0.34
        )
    )
    data = drop / "yolo" / "data.yaml"
    conf = DetectorTrainConfig(
        imgsz=64,
        epochs=1,
        batch=2,
        threads=2,
        warmup_epochs=1.0,
        warmup_bias_lr=0.001,
        close_mosaic=0,
        degrees=5.0,
        scale=0.3,
    )
    result = train_detector(
        data=str(data), out=str(tmp_path / "run"), conf=asdict(conf), eval_synth=str(drop)
    )
    assert result["network_attempts"] == []
    assert "export success" in (tmp_path / "run" / "worker.log").read_text()  # one can follow it
    assert result["torch_threads"] == 2  # Ultralytics alone would have used one
    model = onnx.load(result["onnx"])
    metadata = {p.key: p.value for p in model.metadata_props}
    assert ast.literal_eval(metadata["names"]) == {0: "crater", 1: "rock", 2: "artifact"}
    assert ast.literal_eval(metadata["imgsz"]) == [64, 64]
    folders = (str(tmp_path), str(drop))
    assert not any(f in metadata["description"] for f in folders)  # names no folder here
    weights = (tmp_path / "run" / "run" / "weights" / "best.pt").read_bytes()
    assert not any(f.encode() in weights for f in folders)
    assert {"metrics/mAP50(B)", "metrics/mAP50-95(B)"} <= set(result["metrics"])
    assert (tmp_path / "run" / "val").is_dir()  # the final validation stays inside the run
    args = (tmp_path / "run" / "run" / "args.yaml").read_text()
    assert "model: yolo11n.yaml" in args  # built from its yaml: no pretrained weights
    assert "optimizer: AdamW" in args and "lr0: 0.001" in args  # "auto" would ignore lr0
    assert "warmup_epochs: 1.0" in args and "warmup_bias_lr: 0.001" in args
    assert "close_mosaic: 0" in args and "degrees: 5.0" in args and "scale: 0.3" in args
    pngs = sorted((drop / "yolo" / "images").rglob("*.png"))[:2]
    frames = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in pngs]
    detector = Detector(result["onnx"], DetectorConfig(score_threshold=0.001))
    together = detector.detect(frames)  # a batch of two: the export's batch is dynamic
    alone = [detector.detect([frame])[0] for frame in frames]
    assert len(together) == 2
    for a, b in zip(together, alone, strict=True):
        assert [d.cls for d in a] == [d.cls for d in b]
        np.testing.assert_allclose([d.box for d in a], [d.box for d in b], atol=1e-3)
    scores = json.loads((tmp_path / "run" / "eval.json").read_text())["synthetic_test_sites"]
    assert {"map50", "map50_95", "precision", "recall", "per_class"} <= set(scores)
    assert set(scores["per_class"]) == {"crater", "rock", "artifact"}


@pytest.mark.slow
@pytest.mark.long
def test_a_failed_training_says_why_and_keeps_its_log(tmp_path):
    from roverpipeline.training.train_detector import train

    data = tmp_path / "data.yaml"
    data.write_text(
        f"path: {tmp_path}\nnames: {{0: crater, 1: rock, 2: artifact}}\n"
        "train: images/train\nval: images/val\n"
    )
    for _ in range(2):  # the second run in the same folder keeps the first one's log
        with pytest.raises(RuntimeError) as failure:
            train(DetectorTrainConfig(imgsz=64, epochs=1, batch=2), data, tmp_path / "run")
    message = str(failure.value)
    assert "detector training failed" in message
    assert str(tmp_path / "run" / "worker.log") in message
    assert "images/val" in message  # Ultralytics' own reason, from the log's tail
    log = (tmp_path / "run" / "worker.log").read_text()
    assert log.count("rover-vision train-detector worker") == 2 and "images/val" in log
