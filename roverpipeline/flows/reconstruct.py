"""The reconstruction flow: a drop's sites to placed frames, one metric cloud and mesh per
site, its terrain and hazard maps, the checks that say how far to trust them, and, given
`out`, each site's files there for its users. The nightly stages (ingest to triangulate) and
depth are the same tasks with the same keys, so what the nightly or depth flow committed is
found, not recomputed."""

from __future__ import annotations

from prefect import flow
from prefect.artifacts import create_table_artifact

from roverpipeline.flows.stages import OBJECTS, shared_stages
from roverpipeline.reports import report_after_run, write_reconstruct_report
from roverpipeline.reports.truth import truth_beside
from roverpipeline.tasks import cross_check, depth, export, fuse, place, terrain
from roverpipeline.tasks._stage import run_stages
from rovervision.archive.pairing import DEFAULT_WINDOW_S


def reconstruct_stages(
    poses: str = "odometry",
    site: str | None = None,
    mono: str | None = None,
    mono_weights: str | None = None,
    pair_window_s: float = DEFAULT_WINDOW_S,
    with_export: bool = False,
) -> list:
    """The flow's stages with their configs, in order, the export last if `with_export`
    (benchmarks/reconstruct.py times them)."""
    stages = [
        *shared_stages(OBJECTS, pair_window_s),
        (depth.stage, depth.DepthConfig(mono=mono, mono_weights=mono_weights)),
        (place.stage, place.PlaceStageConfig(poses=poses, site=site)),
        (fuse.stage, fuse.FuseConfig()),
        (terrain.stage, terrain.TerrainConfig()),
        (cross_check.stage, cross_check.CrossCheckConfig()),
    ]
    return [*stages, (export.stage, export.ExportConfig())] if with_export else stages


@flow(name="reconstruct", log_prints=False)
def reconstruct(
    drop: str,
    store: str,
    out: str | None = None,
    site: str | None = None,
    poses: str = "odometry",
    truth: str | None = None,
    mono: str | None = None,
    mono_weights: str | None = None,
    pair_window_s: float = DEFAULT_WINDOW_S,
) -> dict:
    """Reconstruct the sites of `drop` (all, or the one `site` names: a site id or a
    "START/END" window of ISO times) into `store`, placing frames by stereo odometry
    (`poses="odometry"`), by SfM (`"sfm"`) or by the synthetic drop's `truth` folder
    (`"truth"`), and write each site's files under `out` (a folder or an s3:// prefix) if
    given; `mono` adds a monocular source to the range maps, as the depth flow does."""
    stages = reconstruct_stages(poses, site, mono, mono_weights, pair_window_s, out is not None)
    given = {"drop": drop, "truth": truth, "out": out}
    made, counts, results = run_stages(stages, given, store)
    rows = [{"outcome": name, "count": count} for name, count in sorted(counts.items())]
    create_table_artifact(
        key="reconstruct-outcomes", table=rows, description=f"reconstruction of {drop}"
    )
    refs = {name: ref.to_dict() for name, ref in made.items() if name not in given}
    done = {**refs, "counts": counts, "reused": all(result.reused for result in results)}
    report = report_after_run(
        "reconstruct",
        lambda: write_reconstruct_report(store, done, drop=drop, truth=truth or truth_beside(drop)),
    )
    return {**done, **report}
