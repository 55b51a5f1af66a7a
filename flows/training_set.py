"""The training-set flow: a drop's pairs (ingested and enhanced as the nightly flow does) to
whole-frame keypoints labelled by CAHV, split by pair, as one `training_set` artifact."""

from __future__ import annotations

from prefect import flow
from prefect.artifacts import create_table_artifact

from storage import open_store
from tasks import enhance, ingest
from tasks._stage import run_stages
from tasks.training_set import TrainingSetConfig
from tasks.training_set import stage as label


@flow(name="training-set", log_prints=False)
def training_set(drop: str, store: str, truth: str | None = None) -> dict:
    """Label the keypoints of `drop`'s pairs into `store`; `truth` is a synthetic drop's
    truth folder, whose true points are carried beside the labels for evaluation."""
    stages = [
        (ingest.stage, ingest.IngestConfig()),
        (enhance.stage, enhance.EnhanceConfig()),
        (label, TrainingSetConfig()),
    ]
    made, _, _ = run_stages(stages, {"drop": drop, "truth": truth}, store)
    ref = made["training_set"]
    table = open_store(store).read_table(ref, columns=["split", "pair_id"])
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
        description=f"training set {ref.key} from {drop}",
    )
    return {"training_set": ref.to_dict(), "splits": counts, "pairs": made["pairs"].to_dict()}
