"""The distance-network training flow: a rig's training set in, both network variants
trained, scored on its held-out pairs, written as ONNX with cards and registered for that
rig; the promotion gate makes a new network current only if it beats the rig's current one
on the same held-out split."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from roverpipeline.storage import open_store
from roverpipeline.tasks.training_set import sets_by_rig
from roverpipeline.training.tasks import train_ann_variant


@flow(name="train-ann", log_prints=False)
def train_networks(
    store: str,
    out: str,
    training_set: str | None = None,
    variants: tuple[str, ...] = ("paper", "physics"),
    rig_id: str | None = None,
) -> dict:
    """Train `variants` for `rig_id` on `training_set` (its key; default: the rig's newest
    set), or, with no rig given, for every rig with a set, each on its newest one (a
    `training_set` key given alone must hold one rig). Results are keyed by variant; where
    several rigs are trained, by `variant@rig` (the rig id's first 12 characters), each
    rig's files in `out/<rig>/`."""
    if training_set is not None:
        targets = [(rig_id, training_set)]
    else:
        sets = {rig: manifest.key for rig, manifest in sets_by_rig(open_store(store)).items()}
        if not sets:
            raise LookupError(f"{store}: no training set (run rover-vision build-training-set)")
        if rig_id is not None and rig_id not in sets:
            raise LookupError(
                f"{store}: no training set of rig {rig_id}; sets exist for {', '.join(sets)}"
            )
        targets = [(rig_id, sets[rig_id])] if rig_id is not None else sorted(sets.items())
    several = len(targets) > 1
    results = {}
    for rig, key in targets:
        folder = Path(out) / rig[:12] if several and rig else Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        for variant in variants:
            name = f"{variant}@{rig[:12]}" if several and rig else variant
            results[name] = train_ann_variant(store, key, variant, str(folder), rig)
    return results
