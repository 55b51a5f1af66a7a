"""Stage 4, match: SIFT inside the detected boxes of each pair, matched left to right.

Reads the pairs (for their camera models), the enhanced images (pair by pair) and the
detections, and writes two artifacts with one key: `match` (one row per matched keypoint
pair, with the object it belongs to) and `match_rejections` (per pair, how many objects
were dropped and why: the run's rejection table).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import pyarrow as pa
from prefect import task

from rovervision.camera import StereoRig, parse_model
from rovervision.detect import Detection
from rovervision.match import REASONS, MatchConfig, match_objects
from schemas import MATCH_REJECTIONS, MATCHES, ArtifactRef, artifact_key
from storage import IMAGE_PARTITIONS, ArtifactStore, open_store
from tasks.caching import committed_cache_key
from tasks.progress import report_progress
from tasks.retry import failed_on_io
from tasks.stage_inputs import decode_image, pairs_of

STAGE = "match"
REJECTIONS = "match_rejections"
STAGE_VERSION = 1
NO_CAMERA_MODEL = "no_camera_model"  # the pair's products carry no rig to check matches with
PARTITIONS = ("mission", "instrument", "acquisition_date")


@dataclass(frozen=True)
class MatchStageConfig:
    """rovervision.match.MatchConfig's fields (all in the key), and pairs per chunk."""

    margin_px: int = 8
    max_epipolar_px: float = 1.5
    min_range_m: float = 0.3
    max_range_m: float = 200.0
    min_matches: int = 4
    max_keypoints: int = 32
    max_crop_px: int = 64
    chunk_pairs: int = 16

    def core(self) -> MatchConfig:
        params = asdict(self)
        del params["chunk_pairs"]
        return MatchConfig(**params)


def pair_rigs(store: ArtifactStore, pairs: ArtifactRef) -> dict[str, StereoRig | None]:
    """pair_id -> its rig from the models ingest recorded (None where it had none)."""
    rigs = {}
    columns = ["pair_id", "left_model", "right_model"]
    for row in store.read_table(pairs, columns=columns).to_pylist():
        if row["left_model"] and row["right_model"]:
            left = parse_model(row["left_model"], units="m", source=f"{row['pair_id']} left")
            right = parse_model(row["right_model"], units="m", source=f"{row['pair_id']} right")
            rigs[row["pair_id"]] = StereoRig(left, right)
        else:
            rigs[row["pair_id"]] = None
    return rigs


def detections_by_image(rows: list[dict]) -> dict:
    """(pair_id, side) -> its detections in `detection` order, from a detections table."""
    grouped: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        grouped.setdefault((row["pair_id"], row["side"]), []).append(row)
    return {
        key: [
            Detection(r["class"], r["score"], r["x0"], r["y0"], r["x1"], r["y1"])
            for r in sorted(rows, key=lambda r: r["detection"])
        ]
        for key, rows in grouped.items()
    }


def match_key(conf: MatchStageConfig, inputs: list[ArtifactRef]) -> str:
    return artifact_key(STAGE, STAGE_VERSION, asdict(conf), [ref.key for ref in inputs])


def run(
    conf: MatchStageConfig,
    pairs: ArtifactRef,
    enhanced: ArtifactRef,
    detections: ArtifactRef,
    store: ArtifactStore,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[ArtifactRef, ArtifactRef]:
    """Match the detected objects of every pair; returns (matches, rejections)."""
    inputs = [pairs, enhanced, detections]
    key = match_key(conf, inputs)
    rejections_key = artifact_key(REJECTIONS, STAGE_VERSION, asdict(conf), [r.key for r in inputs])
    if store.exists(STAGE, key) and store.exists(REJECTIONS, rejections_key):
        return store.ref(STAGE, key), store.ref(REJECTIONS, rejections_key)
    rigs = pair_rigs(store, pairs)
    found = detections_by_image(store.read_table(detections).to_pylist())
    core = conf.core()
    total = store.manifest(enhanced).rows // 2
    writer_args = {
        "stage_version": STAGE_VERSION,
        "params": asdict(conf),
        "inputs": inputs,
        "partition_by": IMAGE_PARTITIONS,
    }
    with (
        store.writer(STAGE, MATCHES, **writer_args) as out,
        store.writer(REJECTIONS, MATCH_REJECTIONS, **writer_args) as refused,
    ):
        rows: list[dict] = []
        dropped: list[dict] = []
        done = 0
        for pair in pairs_of(store, enhanced):
            pair_id = pair[0]["pair_id"]
            where = {name: pair[0][name] for name in PARTITIONS}
            left_boxes = found.get((pair_id, "left"), [])
            right_boxes = found.get((pair_id, "right"), [])
            rig = rigs.get(pair_id)
            if len(pair) == 2 and rig is None and left_boxes:
                dropped.append(
                    {
                        "pair_id": pair_id,
                        "reason": NO_CAMERA_MODEL,
                        "objects": len(left_boxes),
                        **where,
                    }
                )
            elif len(pair) == 2 and left_boxes:
                images = [decode_image(image) for image in pair]
                result = match_objects(*images, left_boxes, right_boxes, rig, core)
                for index, obj in enumerate(result.objects):
                    for (xl, yl), (xr, yr) in zip(obj.px_left, obj.px_right, strict=True):
                        rows.append(
                            {
                                "pair_id": pair_id,
                                "object": index,
                                "left_detection": obj.left,
                                "right_detection": obj.right,
                                "x_left": xl,
                                "y_left": yl,
                                "x_right": xr,
                                "y_right": yr,
                                **where,
                            }
                        )
                dropped += [
                    {
                        "pair_id": pair_id,
                        "reason": reason,
                        "objects": result.rejected[reason],
                        **where,
                    }
                    for reason in REASONS
                    if result.rejected[reason]
                ]
            done += 1
            if done % conf.chunk_pairs == 0:
                out.write(pa.Table.from_pylist(rows, schema=MATCHES.schema))
                refused.write(pa.Table.from_pylist(dropped, schema=MATCH_REJECTIONS.schema))
                rows, dropped = [], []
                if progress:
                    progress(done, total)
        out.write(pa.Table.from_pylist(rows, schema=MATCHES.schema))
        refused.write(pa.Table.from_pylist(dropped, schema=MATCH_REJECTIONS.schema))
        if progress:
            progress(done, total)
    return out.ref, refused.ref


def _cache_key(context, parameters: dict) -> str:
    """The matches artifact key (tasks.caching)."""
    inputs = [ArtifactRef.from_dict(parameters[k]) for k in ("pairs", "enhanced", "detections")]
    key = match_key(MatchStageConfig(**parameters["conf"]), inputs)
    return committed_cache_key(context, STAGE, key, parameters["store_uri"])


@task(
    name="match",
    cache_key_fn=_cache_key,
    persist_result=True,
    retries=2,
    retry_delay_seconds=[2, 10],
    retry_condition_fn=failed_on_io,
)
def match(conf: dict, pairs: dict, enhanced: dict, detections: dict, store_uri: str) -> dict:
    """Prefect task: match the detected objects; returns the matches and rejections references."""
    matches, rejections = run(
        MatchStageConfig(**conf),
        ArtifactRef.from_dict(pairs),
        ArtifactRef.from_dict(enhanced),
        ArtifactRef.from_dict(detections),
        open_store(store_uri),
        report_progress(STAGE),
    )
    return {"matches": matches.to_dict(), "rejections": rejections.to_dict()}
