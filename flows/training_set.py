"""The training-set flow: a drop's pairs (ingested and enhanced as the nightly flow does) to
whole-frame keypoints labelled by CAHV, split by pair, as one `training_set` artifact."""

from __future__ import annotations

from dataclasses import asdict

from prefect import flow
from prefect.artifacts import create_table_artifact

from schemas import ArtifactRef
from storage import open_store
from tasks.enhance import EnhanceConfig, enhance
from tasks.ingest import IngestConfig, ingest
from tasks.training_set import TrainingSetConfig, build


@flow(name="training-set", log_prints=False)
def training_set(drop: str, store: str, truth: str | None = None) -> dict:
    """Label the keypoints of `drop`'s pairs into `store`; `truth` is a synthetic drop's
    truth folder, whose true points are carried beside the labels for evaluation."""
    ingested = ingest(asdict(IngestConfig()), drop, store)
    enhanced = enhance(asdict(EnhanceConfig()), ingested["pairs"], store)
    ref = build(asdict(TrainingSetConfig()), ingested["pairs"], enhanced, store, truth)
    table = open_store(store).read_table(ArtifactRef.from_dict(ref), columns=["split", "pair_id"])
    splits: dict[str, dict[str, set | int]] = {}
    for row in table.to_pylist():
        entry = splits.setdefault(row["split"], {"pairs": set(), "keypoints": 0})
        entry["pairs"].add(row["pair_id"])
        entry["keypoints"] += 1
    counts = {
        name: {"pairs": len(e["pairs"]), "keypoints": e["keypoints"]}
        for name, e in sorted(splits.items())
    }
    create_table_artifact(
        key="training-set",
        table=[{"split": name, **c} for name, c in counts.items()],
        description=f"training set {ref['key']} from {drop}",
    )
    return {"training_set": ref, "splits": counts, "pairs": ingested["pairs"]}
