"""The nightly flow: a new archive drop in; products and pairs, their enhanced images, the
objects detected in them, their matched keypoints and their distances (`objects`) out."""

from __future__ import annotations

from prefect import flow
from prefect.artifacts import create_table_artifact

from roverpipeline.flows.cluster import DEFAULT_PART_PAIRS
from roverpipeline.flows.parts import run_on_dask
from roverpipeline.flows.stages import OBJECTS, shared_stages
from roverpipeline.reports import report_after_run, write_nightly_report
from roverpipeline.reports.truth import truth_beside
from roverpipeline.tasks._stage import run_stages
from rovervision.archive.pairing import DEFAULT_WINDOW_S


@flow(name="nightly", log_prints=False)
def nightly(
    drop: str,
    store: str,
    pair_window_s: float = DEFAULT_WINDOW_S,
    detector: str | None = None,
    dask: str | None = None,
    part_pairs: int | None = None,
) -> dict:
    """Ingest `drop` (a folder or s3:// prefix of products) into `store`, enhance its pairs,
    detect objects (the shipped detector unless `detector` names a model), match them left
    to right and triangulate their distances. With `dask` (a scheduler's address, or
    "local:N" for N local workers) the stages after ingest run in parts of `part_pairs`
    pairs (default 16) on that Dask cluster."""
    # ingest, then the stages that work pair by pair
    ingest_stage, *pair_stages = shared_stages(OBJECTS, pair_window_s, detector)
    made, counts, results = run_stages([ingest_stage], {"drop": drop}, store)
    # a drop that pairs nothing new (one delivered before, copied again) ends here: the
    # stages after would only commit empty artifacts
    if made["pairs"].rows:
        if dask:
            parts = part_pairs or DEFAULT_PART_PAIRS
            done = run_on_dask(pair_stages, made, store, dask, parts)
        else:
            done = run_stages(pair_stages, made, store)
        made, counts, results = done[0], {**counts, **done[1]}, results + done[2]
    rows = [{"outcome": name, "count": count} for name, count in sorted(counts.items())]
    create_table_artifact(key="nightly-outcomes", table=rows, description=f"nightly run on {drop}")
    refs = {name: ref.to_dict() for name, ref in made.items() if name != "drop"}
    # "reused" only when no stage wrote: a run resumed after a crash may find ingest committed
    # and still write every later stage
    done = {**refs, "counts": counts, "reused": all(result.reused for result in results)}
    report = report_after_run(
        "nightly", lambda: write_nightly_report(store, done, drop=drop, truth=truth_beside(drop))
    )
    return {**done, **report}
