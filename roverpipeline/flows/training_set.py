"""The training-set flows: whole-frame keypoints labelled by CAHV, pair by pair, into one
versioned `training_set` artifact per rig.

`training_sets` builds from every pair the store holds (a drop, when given, is ingested
and enhanced first): only pairs never labelled are labelled, and each rig's set is assembled
from the stored labels. `training_set` builds the set of one drop's pairs (eval-distances
scores a drop's own held-out pairs).
"""

from __future__ import annotations

from dataclasses import asdict

from prefect import flow, task
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NO_CACHE

from roverpipeline.flows.stages import INTAKE, shared_stages
from roverpipeline.storage import open_store
from roverpipeline.tasks._stage import config_from_dict, failed_on_io, run_stages
from roverpipeline.tasks.progress import report_progress
from roverpipeline.tasks.training_set import (
    Filters,
    NoPairs,
    PairPlan,
    TrainingSetConfig,
    assemble_set,
    label_group,
    plan_pairs,
    summarize,
    why_no_pairs,
)
from roverpipeline.tasks.training_set import stage as label
from rovervision.training_set import LabelConfig

# what each run of these tasks writes is keyed in the store, so a retry or a rerun finds it
_STORE_TASK = {
    "cache_policy": NO_CACHE,
    "retries": 2,
    "retry_delay_seconds": [2, 10],
    "retry_condition_fn": failed_on_io,
}


@task(name="label-pairs", **_STORE_TASK)
def label_pairs(store_uri: str, conf: dict, group: list[dict]) -> int:
    """Prefect task: label the pairs of one enhanced artifact not labelled yet."""
    pairs = [PairPlan.from_dict(pair) for pair in group]
    return label_group(
        open_store(store_uri),
        config_from_dict(LabelConfig, conf),
        pairs,
        report_progress(f"label {pairs[0].enhanced_key[:8]}"),
    )


@task(name="assemble-training-set", **_STORE_TASK)
def assemble(store_uri: str, conf: dict, rig_id: str, pairs: list[dict]) -> dict:
    """Prefect task: one rig's set from its pairs' stored labels (no image is read)."""
    plans = [PairPlan.from_dict(pair) for pair in pairs]
    return assemble_set(open_store(store_uri), config_from_dict(LabelConfig, conf), rig_id, plans)


@flow(name="training-sets", log_prints=False)
def training_sets(
    store: str,
    drop: str | None = None,
    truth: list[str] | None = None,
    rig_id: str | None = None,
    mission: str | None = None,
    since: str | None = None,
    until: str | None = None,
) -> dict:
    """Label every pair of `store` that the filters keep (after ingesting and enhancing
    `drop`, when given) and assemble one set per rig; `truth` are synthetic drops' truth
    folders, a pair taking the one holding its frames. Returns the totals, per split and
    per rig (with the pairs new since the rig's previous set)."""
    if drop is not None:
        run_stages(shared_stages(INTAKE), {"drop": drop}, store)
    conf = LabelConfig()
    filters = Filters(rig_id, mission, since, until)
    plan = plan_pairs(open_store(store), conf, truth or [], filters)
    if not plan.pairs:
        raise NoPairs(f"{store}: no pair to label ({why_no_pairs(plan, filters)})")
    futures = [
        label_pairs.submit(store, asdict(conf), [asdict(p) for p in group])
        for group in plan.to_label()
    ]
    labelled = sum(future.result() for future in futures)
    sets = {
        rig: assemble(store, asdict(conf), rig, [asdict(p) for p in pairs])
        for rig, pairs in plan.by_rig().items()
    }
    summary = summarize(sets, labelled, plan.skipped)
    create_table_artifact(
        key="training-sets",
        table=[
            {"rig": rig, "split": name, **counts}
            for rig, built in summary["rigs"].items()
            for name, counts in built["splits"].items()
        ],
        description=f"training sets of {store}: {summary['pairs']} pairs, "
        f"{summary['new_pairs']} new, {labelled} labelled now",
    )
    return summary


@flow(name="training-set", log_prints=False)
def training_set(
    drop: str, store: str, truth: str | None = None, rig_id: str | None = None
) -> dict:
    """Label the keypoints of `drop`'s pairs into `store` and assemble their set (of
    `rig_id`, where the drop holds several rigs); `truth` is a synthetic drop's truth
    folder, whose true points are carried beside the labels for evaluation."""
    stages = [*shared_stages(INTAKE), (label, TrainingSetConfig(rig_id=rig_id))]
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
