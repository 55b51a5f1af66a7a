"""The detector training flow: train YOLO on a YOLO dataset, export to ONNX, and score the
export as the pipeline runs it on held-out synthetic sites and on a real labelled split."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from prefect import flow
from prefect.artifacts import create_table_artifact

from roverpipeline.training.tasks import evaluate_detector, train_detector_run
from roverpipeline.training.train_detector import DetectorTrainConfig


@flow(name="train-detector", log_prints=False)
def train_detector(
    data: str,
    out: str,
    conf: dict | None = None,
    eval_synth: str | None = None,
    eval_coco: str | None = None,
) -> dict:
    """Train on `data` (a YOLO data.yaml) into `out`; score on a synth drop and/or a COCO split.

    The scores go to `out`/eval.json and to a table artifact "detector-scores".
    """
    trained = train_detector_run(conf or asdict(DetectorTrainConfig()), data, out)
    scores = {}
    if eval_synth:
        scores["synthetic_test_sites"] = evaluate_detector(trained["onnx"], eval_synth, "synth")
    if eval_coco:
        scores["real_test"] = evaluate_detector(trained["onnx"], eval_coco, "coco")
    if scores:
        (Path(out) / "eval.json").write_text(json.dumps(scores, indent=2) + "\n")
        rows = [
            {"test set": name, **{k: s[k] for k in ("map50", "map50_95", "precision", "recall")}}
            for name, s in scores.items()
        ]
        create_table_artifact(key="detector-scores", table=rows, description=trained["onnx"])
    return {**trained, "scores": scores}
