"""The distance-network training flow: a training-set artifact in, both network variants
trained, scored on its held-out pairs, written as ONNX with cards and registered per rig;
the promotion gate makes a new network current only if it beats the current one on the
same held-out split."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from storage import open_store
from training.tasks import train_ann_variant


@flow(name="train-ann", log_prints=False)
def train_networks(
    store: str,
    out: str,
    training_set: str | None = None,
    variants: tuple[str, ...] = ("paper", "physics"),
) -> dict:
    """Train `variants` on the training set `training_set` (its key; default: the newest)."""
    if training_set is None:
        built = open_store(store).catalog("training_set").to_pylist()
        if not built:
            raise LookupError(f"{store}: no training set (run rover-vision build-training-set)")
        training_set = max(built, key=lambda m: m["created"])["key"]
    Path(out).mkdir(parents=True, exist_ok=True)
    return {variant: train_ann_variant(store, training_set, variant, out) for variant in variants}
