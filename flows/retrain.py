"""The weekly retraining flow: the training set rebuilt from a drop (the week's, or the
whole archive's prefix), both distance-network variants trained on it, and each promoted
only if it beats the rig's current network on the same held-out pairs (the registry's gate).
Its two halves are the training-set and train-ann flows, run here as subflows."""

from __future__ import annotations

from prefect import flow

from flows.train_ann import train_networks
from flows.training_set import training_set


@flow(name="retrain-distances", log_prints=False)
def retrain_distances(
    drop: str,
    store: str,
    out: str,
    truth: str | None = None,
    variants: tuple[str, ...] = ("paper", "physics"),
) -> dict:
    """Build the training set of `drop` into `store`, train `variants` on it (ONNX files and
    cards into `out`) and promote those that pass the gate; returns both flows' results."""
    built = training_set(drop=drop, store=store, truth=truth)
    trained = train_networks(
        store=store, out=out, training_set=built["training_set"]["key"], variants=variants
    )
    return {"training_set": built, "trained": trained}
