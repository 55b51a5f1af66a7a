"""Stage 4, match: SIFT inside the detected boxes of each pair, matched left to right.

Reads the pairs (for their camera models), the enhanced images (pair by pair) and the
detections, and writes two artifacts with one key: `match` (one row per matched keypoint
pair, with the object it belongs to) and `match_rejections` (per pair, how many objects
were dropped and why: the run's rejection table). Pairs are matched `threads` at a time
(SIFT lets go of the GIL), and written in their order.
"""

from __future__ import annotations

from contextlib import closing
from dataclasses import asdict, dataclass, field

import numpy as np
import pyarrow as pa

from roverpipeline.schemas import MATCH_REJECTIONS, MATCHES, ArtifactRef, artifact_key
from roverpipeline.storage import IMAGE_PARTITIONS, ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.readers import decode_image, detections_by_image, pair_rigs, pairs_of
from roverpipeline.tasks.workers import ordered_map
from rovervision.match import REASONS, MatchConfig, match_objects

STAGE = "match"
REJECTIONS = "match_rejections"
STAGE_VERSION = 3  # 3: each right keypoint refined by Lucas-Kanade
NO_CAMERA_MODEL = "no_camera_model"  # the pair's products carry no rig to check matches with
INPUTS = ("pairs", "enhanced", "detections")


@dataclass(frozen=True)
class MatchStageConfig:
    """The core's matching parameters and pairs per chunk (the key), and the pairs matched
    side by side (not in the key: they change how fast, not what)."""

    match: MatchConfig = field(default_factory=MatchConfig)
    chunk_pairs: int = 16
    threads: int = 2

    def key_params(self) -> dict:
        return {**asdict(self.match), "chunk_pairs": self.chunk_pairs}


def _artifact_key(name: str, conf: MatchStageConfig, inputs: Inputs) -> str:
    return artifact_key(name, STAGE_VERSION, conf.key_params(), [inputs[n].key for n in INPUTS])


def key(conf: MatchStageConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The matches artifact key (the rejections' key differs by its name only)."""
    return _artifact_key(STAGE, conf, inputs)


def _rejections_key(conf: MatchStageConfig, inputs: Inputs) -> str:
    return _artifact_key(REJECTIONS, conf, inputs)


def _result(matches: ArtifactRef, rejections: ArtifactRef, *, reused: bool) -> StageResult:
    outputs = {"matches": matches, "match_rejections": rejections}
    return StageResult(outputs, {"matched_keypoints": matches.rows}, reused)


def _pair_matches(
    conf: MatchStageConfig, pair: list[dict], left_boxes, right_boxes, rig
) -> tuple[pa.Table | None, list[dict]]:
    """One pair's matched keypoints (a table, None if it has none) and its rejection rows."""
    pair_id = pair[0]["pair_id"]
    where = {name: pair[0][name] for name in IMAGE_PARTITIONS}
    if len(pair) != 2 or not left_boxes:
        return None, []
    if rig is None:
        return None, [
            {"pair_id": pair_id, "reason": NO_CAMERA_MODEL, "objects": len(left_boxes), **where}
        ]
    images = [decode_image(image) for image in pair]
    result = match_objects(*images, left_boxes, right_boxes, rig, conf.match)
    dropped = [
        {"pair_id": pair_id, "reason": reason, "objects": result.rejected[reason], **where}
        for reason in REASONS
        if result.rejected[reason]
    ]
    if not result.objects:
        return None, dropped
    sizes = [len(obj.px_left) for obj in result.objects]
    px_left = np.concatenate([obj.px_left for obj in result.objects]).reshape(-1, 2)
    px_right = np.concatenate([obj.px_right for obj in result.objects]).reshape(-1, 2)
    n = len(px_left)
    columns = {
        "pair_id": [pair_id] * n,
        "object": np.repeat(np.arange(len(sizes)), sizes),
        "left_detection": np.repeat([obj.left for obj in result.objects], sizes),
        "right_detection": np.repeat([obj.right for obj in result.objects], sizes),
        "x_left": px_left[:, 0],
        "y_left": px_left[:, 1],
        "x_right": px_right[:, 0],
        "y_right": px_right[:, 1],
        **{name: [value] * n for name, value in where.items()},
    }
    return pa.table(columns), dropped


def _table(tables: list[pa.Table]) -> pa.Table:
    return pa.concat_tables(tables) if tables else MATCHES.schema.empty_table()


def run(
    conf: MatchStageConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """Match the detected objects of every pair; returns at once if this was done before."""
    pairs, enhanced, detections = (inputs[name] for name in INPUTS)
    matches_key, rejections_key = output_key, _rejections_key(conf, inputs)
    if store.exists(STAGE, matches_key) and store.exists(REJECTIONS, rejections_key):
        return _result(
            store.ref(STAGE, matches_key), store.ref(REJECTIONS, rejections_key), reused=True
        )
    rigs = pair_rigs(store, pairs)
    columns = ["pair_id", "side", "detection", "class", "score", "x0", "y0", "x1", "y1"]
    found = detections_by_image(store.read_table(detections, columns=columns).to_pylist())
    total = store.manifest(enhanced).rows // 2
    writer_args = {
        "stage_version": STAGE_VERSION,
        "params": conf.key_params(),
        "inputs": [pairs, enhanced, detections],
        "partition_by": IMAGE_PARTITIONS,
    }

    def match_pair(pair: list[dict]) -> tuple[pa.Table | None, list[dict]]:
        pair_id = pair[0]["pair_id"]
        left_boxes = found.get((pair_id, "left"), [])
        right_boxes = found.get((pair_id, "right"), [])
        return _pair_matches(conf, pair, left_boxes, right_boxes, rigs.get(pair_id))

    with (
        store.writer(STAGE, MATCHES, **writer_args) as out,
        store.writer(REJECTIONS, MATCH_REJECTIONS, **writer_args) as refused,
        closing(
            ordered_map(match_pair, pairs_of(store, enhanced, IMAGE_PARTITIONS), conf.threads)
        ) as matched,
    ):
        tables: list[pa.Table] = []
        dropped: list[dict] = []
        done = 0
        for table, pair_dropped in matched:
            if table is not None:
                tables.append(table)
            dropped += pair_dropped
            done += 1
            if done % conf.chunk_pairs == 0:
                out.write(_table(tables))
                refused.write(pa.Table.from_pylist(dropped, schema=MATCH_REJECTIONS.schema))
                tables, dropped = [], []
                if progress:
                    progress(done, total)
        out.write(_table(tables))
        refused.write(pa.Table.from_pylist(dropped, schema=MATCH_REJECTIONS.schema))
        if progress:
            progress(done, total)
    return _result(out.ref, refused.ref, reused=False)


stage = Stage(STAGE, MatchStageConfig, INPUTS, run, key)
