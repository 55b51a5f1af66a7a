"""Stage 5, triangulate: the matched keypoints of every object to 3D, and per object its
distance, as the `objects` table (the paper's figure 2, with method and model ids).

Methods: `cahv` (least squares on the pair's own camera models), `network` (the distance
network serving the pair's rig: tasks.networks) and `auto`, the default: the network where
one serves the rig, CAHV otherwise. `network` also triangulates a rig no network serves by CAHV,
and counts those objects and rigs in its outcomes; it refuses pairs no network serves at all,
whose objects would be CAHV's alone. The networks chosen (their sha256 per rig, null for
CAHV) are part of the key, so promoting a new network gives a new objects table.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from roverpipeline.schemas import OBJECTS, ArtifactRef, artifact_key
from roverpipeline.storage import IMAGE_PARTITIONS, ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.networks import network_for_rig
from roverpipeline.tasks.readers import detections_by_image, pair_rigs, rig_ids
from rovervision.distance_net import DistanceNetwork
from rovervision.distances import CahvLeastSquares, object_distances
from rovervision.match import MatchedObject

STAGE = "triangulate"
STAGE_VERSION = 3  # 3: the network method is named `network`
METHODS = ("auto", "cahv", "network")
INPUTS = ("pairs", "detections", "matches")


@dataclass(frozen=True)
class TriangulateConfig:
    """The method (part of the key) and pairs per chunk."""

    method: str = "auto"
    chunk_pairs: int = 64

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(
                f"unknown triangulation method {self.method!r} (known: {', '.join(METHODS)})"
            )


def networks_by_rig(
    conf: TriangulateConfig, store: ArtifactStore, rig_ids: set[str | None]
) -> dict[str | None, DistanceNetwork | None]:
    """The network each rig is triangulated with (None: CAHV). `network` with no network for
    any rig of the pairs is refused: its objects would be CAHV's, under another key."""
    if conf.method == "cahv":
        return dict.fromkeys(rig_ids)
    chosen = {rig: network_for_rig(store, rig) for rig in rig_ids}
    known = sorted(rig for rig in chosen if rig is not None)
    if conf.method == "network" and known and all(chosen[rig] is None for rig in known):
        raise LookupError(
            f"method 'network': no distance network serves any rig of the pairs ({', '.join(known)}); "
            "auto or cahv triangulates them by CAHV"
        )
    return chosen


def _params(conf: TriangulateConfig, networks: dict) -> dict:
    shas = {str(rig): (net.model_sha256 if net else None) for rig, net in networks.items()}
    return {**asdict(conf), "networks": shas}


def _matched_by_pair(table: pa.Table) -> dict[str, tuple[list[MatchedObject], dict]]:
    """pair_id -> its matched objects in `object` order (each object's keypoints in the
    table's order) and the pair's partition values, from a matches table."""
    if table.num_rows == 0:
        return {}
    # a stable sort: within an object the keypoints keep their order
    table = table.take(pc.sort_indices(table, [("pair_id", "ascending"), ("object", "ascending")]))
    pair_ids = table.column("pair_id").to_numpy(zero_copy_only=False)
    objects = table.column("object").to_numpy()
    px_left = np.column_stack([table.column(c).to_numpy() for c in ("x_left", "y_left")])
    px_right = np.column_stack([table.column(c).to_numpy() for c in ("x_right", "y_right")])
    left = table.column("left_detection").to_numpy()
    right = table.column("right_detection").to_numpy()
    first = np.ones(len(objects), bool)
    first[1:] = (pair_ids[1:] != pair_ids[:-1]) | (objects[1:] != objects[:-1])
    starts = np.flatnonzero(first)
    ends = np.append(starts[1:], len(objects))
    where = {name: table.column(name).take(starts).to_pylist() for name in IMAGE_PARTITIONS}
    by_pair: dict[str, tuple[list[MatchedObject], dict]] = {}
    for index, (start, end) in enumerate(zip(starts.tolist(), ends.tolist())):
        pair_id = pair_ids[start]
        if pair_id not in by_pair:
            by_pair[pair_id] = ([], {name: where[name][index] for name in IMAGE_PARTITIONS})
        by_pair[pair_id][0].append(
            MatchedObject(
                int(left[start]), int(right[start]), px_left[start:end], px_right[start:end]
            )
        )
    return by_pair


def key(conf: TriangulateConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The objects artifact key: the method, the networks it chose and the inputs."""
    networks = networks_by_rig(conf, store, set(rig_ids(store, inputs["pairs"]).values()))
    input_keys = [inputs[name].key for name in INPUTS]
    return artifact_key(STAGE, STAGE_VERSION, _params(conf, networks), input_keys)


def _result(
    conf: TriangulateConfig,
    networks: dict,
    objects: ArtifactRef,
    store: ArtifactStore,
    *,
    reused: bool,
) -> StageResult:
    """Counts the objects, and under `network` the objects and rigs CAHV stood in for."""
    counts = {"objects": objects.rows}
    if conf.method == "network":
        methods = store.read_table(objects, columns=["method"]).column("method").to_pylist()
        counts["objects_cahv_fallback"] = methods.count("cahv")
        counts["rigs_cahv_fallback"] = sum(
            1 for rig, net in networks.items() if rig is not None and net is None
        )
    return StageResult({"objects": objects}, counts, reused)


def run(
    conf: TriangulateConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """The objects table of the matched objects; returns at once if this was done before."""
    pairs, detections, matches = (inputs[name] for name in INPUTS)
    pair_rig_ids = rig_ids(store, pairs)
    networks = networks_by_rig(conf, store, set(pair_rig_ids.values()))
    params = _params(conf, networks)
    if store.exists(STAGE, output_key):
        done = store.ref(STAGE, output_key)
        return _result(conf, networks, done, store, reused=True)
    rigs = pair_rigs(store, pairs)
    columns = ["pair_id", "side", "detection", "class", "score", "x0", "y0", "x1", "y1"]
    detected = store.read_table(detections, columns=[*columns, "model_sha256"])
    boxes = detections_by_image(detected.select(columns).to_pylist())
    detector = dict(
        zip(
            detected.column("pair_id").to_pylist(),
            detected.column("model_sha256").to_pylist(),
            strict=True,
        )
    )
    by_pair = _matched_by_pair(store.read_table(matches))
    with store.writer(
        STAGE,
        OBJECTS,
        stage_version=STAGE_VERSION,
        params=params,
        inputs=[pairs, detections, matches],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        ordered = sorted(by_pair)
        for start in range(0, len(ordered), conf.chunk_pairs):
            rows = []
            for pair_id in ordered[start : start + conf.chunk_pairs]:
                rig, (matched, where) = rigs[pair_id], by_pair[pair_id]
                left, right = boxes[(pair_id, "left")], boxes[(pair_id, "right")]
                method = networks.get(pair_rig_ids.get(pair_id)) or CahvLeastSquares(rig)
                found = object_distances(matched, left, right, rig, method)
                for o in found:  # numbered as the match table numbers them
                    rows.append(
                        {
                            "pair_id": pair_id,
                            "object": o.match,
                            "class": o.cls,
                            "score": o.score,
                            **dict(
                                zip(
                                    ("left_x0", "left_y0", "left_x1", "left_y1"),
                                    o.box_left,
                                    strict=True,
                                )
                            ),
                            **dict(
                                zip(
                                    ("right_x0", "right_y0", "right_x1", "right_y1"),
                                    o.box_right,
                                    strict=True,
                                )
                            ),
                            "n_keypoints": o.n_keypoints,
                            "range_m": o.range_m,
                            "range_q25_m": o.range_q25_m,
                            "range_q75_m": o.range_q75_m,
                            "x_m": o.x_m,
                            "y_m": o.y_m,
                            "z_m": o.z_m,
                            "miss_m": None if np.isnan(o.miss_m) else o.miss_m,
                            "method": o.method,
                            "model_sha256": o.model_sha256,
                            "beyond_training": o.beyond_training,
                            "detector_sha256": detector.get(pair_id),
                            "rig_id": pair_rig_ids.get(pair_id),
                            **where,
                        }
                    )
            out.write(pa.Table.from_pylist(rows, schema=OBJECTS.schema))
            if progress:
                progress(min(start + conf.chunk_pairs, len(ordered)), len(ordered))
        if not ordered:
            out.write(pa.Table.from_pylist([], schema=OBJECTS.schema))
    return _result(conf, networks, out.ref, store, reused=False)


stage = Stage(STAGE, TriangulateConfig, INPUTS, run, key)
