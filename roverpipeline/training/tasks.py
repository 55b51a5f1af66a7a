"""The Prefect tasks of the training flows: a detector training run, a detector's scores,
and one distance-network variant made and released.

None is cached: each writes model files, scores and registry rows rather than artifacts,
and a new run is a new model. A distance network is made current only if it beats the
current one on the same held-out split (the promotion gate).
"""

from __future__ import annotations

import json
from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE

from roverpipeline.storage import ModelRegistry, open_store
from roverpipeline.training.eval_detector import (
    coco_images,
    evaluate_model,
    json_safe,
    synth_images,
)
from roverpipeline.training.train_detector import DetectorTrainConfig, train
from rovervision.distance_net import DistanceNetwork


@task(name="train-detector", cache_policy=NO_CACHE)
def train_detector_run(conf: dict, data_yaml: str, out_dir: str) -> dict:
    """Prefect task: one training run; returns where its weights and ONNX model are."""
    result = train(DetectorTrainConfig(**conf), Path(data_yaml), Path(out_dir))
    return {
        "weights": str(result.weights),
        "onnx": str(result.onnx),
        "metrics": result.metrics,
        "network_attempts": result.network_attempts,
        "torch_threads": result.torch_threads,
    }


@task(name="eval-detector", cache_policy=NO_CACHE)
def evaluate_detector(model: str, source: str, kind: str) -> dict:
    """Prefect task: score a trained model on a COCO split folder or a synthetic drop's test sites."""
    images = coco_images(Path(source)) if kind == "coco" else synth_images(Path(source))
    return json_safe({**evaluate_model(Path(model), images), "data": source})


@task(name="train-ann", cache_policy=NO_CACHE)
def train_ann_variant(
    store_uri: str, key: str, variant: str, out: str, rig_id: str | None = None
) -> dict:
    """Train one variant on the pairs of `rig_id` (None: the set's one rig) of training set
    `key`, score it on the test split, write ONNX and card, register it for that rig."""
    # torch is imported only when a network is trained
    from roverpipeline.training.ann_data import load_training_data, score_network
    from roverpipeline.training.train_ann import AnnConfig, card, train_ann

    store = open_store(store_uri)
    data = load_training_data(store, store.ref("training_set", key), rig_id)
    target = Path(out) / f"distance-{variant}.onnx"
    result = train_ann(
        AnnConfig(variant=variant),
        data.splits["train"],
        data.splits["val"],
        data.rig,
        data.rig_id,
        target,
    )
    scores = score_network(DistanceNetwork(target), data)
    text = card(variant, result, scores, data, f"training_set artifact {key}")
    target.with_suffix(".md").write_text(text)
    target.with_suffix(".eval.json").write_text(json.dumps(scores, indent=2) + "\n")
    metrics = {
        "test_vs_cahv_median_cm": scores["vs_cahv"]["median_cm"],
        "val_mae_m": result.val_mae_m,
    }
    name = f"distance-{variant}"
    registry = ModelRegistry(store)
    sha256 = registry.register(
        target.read_bytes(), name=name, rig_id=data.rig_id, card=text, metrics=metrics
    )
    current = registry.current(data.rig_id, name)
    current_value = None
    if current is not None and current["sha256"] != sha256:  # score it on the same split
        model = registry.get(current["sha256"], data.rig_id)
        path = target.with_name(f"current-{model.sha256}.onnx")
        path.write_bytes(model.onnx)
        current_value = score_network(DistanceNetwork(path), data)["vs_cahv"]["median_cm"]
        path.unlink()
    promoted = registry.promote_if_better(
        sha256,
        data.rig_id,
        name,
        "test_vs_cahv_median_cm",
        scores["vs_cahv"]["median_cm"],
        current_value,
    )
    return {
        "rig_id": data.rig_id,
        "training_set": key,
        "onnx": str(target),
        "sha256": sha256,
        "scores": scores,
        "metadata": result.metadata,
        "promoted": promoted,
        "current_value": current_value,
    }
