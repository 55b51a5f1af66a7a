"""The weekly retraining flow: the training sets rebuilt from the whole store (after
ingesting and enhancing the week's drop, when given; only pairs never labelled are
labelled), both distance-network variants trained on each rig's set, and each promoted only
if it beats the rig's current network on the same held-out pairs (the registry's gate). Its
halves are the training-sets and train-ann flows, run here as subflows."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from roverpipeline.flows.train_ann import train_networks
from roverpipeline.flows.training_set import training_sets


@flow(name="retrain-distances", log_prints=False)
def retrain_distances(
    drop: str | None,
    store: str,
    out: str,
    truth: str | list[str] | None = None,
    variants: tuple[str, ...] = ("paper", "physics"),
    rig_id: str | None = None,
) -> dict:
    """Rebuild the training sets of `store` (of `rig_id` only, when given), train `variants`
    on each rig's set (ONNX files and cards into `out`, in `out/<rig>/` where several rigs
    are trained) and promote those that pass the gate; returns the build's summary and, per
    rig, each variant's result."""
    truths = [truth] if isinstance(truth, str) else truth
    built = training_sets(store=store, drop=drop, truth=truths, rig_id=rig_id)
    several = len(built["rigs"]) > 1
    trained = {
        rig: train_networks(
            store=store,
            out=str(Path(out) / rig[:12]) if several else out,
            training_set=summary["training_set"]["key"],
            variants=variants,
            rig_id=rig,
        )
        for rig, summary in built["rigs"].items()
    }
    return {"training_set": built, "trained": trained}
