"""Stage 6, label: the distance network's training set from the enhanced pairs of a drop.

Whole-frame keypoints of every pair, CAHV-labelled on the pair's own camera models, split
by pair (no pair in two splits), written as one versioned `training_set` artifact. Given
a synthetic drop's truth folder, each keypoint also carries its true point, for evaluation
only; the folder enters the key through a digest of its options file, not its path.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
from prefect import task

from rovervision.training_set import LabelConfig, label_pair, split_of, true_points
from schemas import TRAINING_SET, ArtifactRef, artifact_key
from storage import IMAGE_PARTITIONS, ArtifactStore, open_store
from tasks.caching import committed_cache_key
from tasks.match import PARTITIONS, pair_rigs
from tasks.progress import report_progress
from tasks.retry import failed_on_io
from tasks.stage_inputs import decode_image, pairs_of

STAGE = "training_set"
STAGE_VERSION = 1


@dataclass(frozen=True)
class TrainingSetConfig:
    """rovervision.training_set.LabelConfig's fields (all in the key), pairs per chunk."""

    grid: int = 16
    per_cell: int = 24
    max_epipolar_px: float = 1.0
    min_range_m: float = 0.5
    max_range_m: float = 20.0
    chunk_pairs: int = 8

    def core(self) -> LabelConfig:
        params = asdict(self)
        del params["chunk_pairs"]
        return LabelConfig(**params)


def truth_digest(truth: Path | None) -> str | None:
    """What identifies a synthetic drop's truth: the sha256 of its options file."""
    if truth is None:
        return None
    options = Path(truth) / "options.json"
    if not options.is_file():
        raise FileNotFoundError(f"{truth}: no options.json (a `rover-vision synth` truth folder?)")
    return hashlib.sha256(options.read_bytes()).hexdigest()


def training_set_key(
    conf: TrainingSetConfig, pairs: ArtifactRef, enhanced: ArtifactRef, truth: Path | None
) -> str:
    params = {**asdict(conf), "truth": truth_digest(truth)}
    return artifact_key(STAGE, STAGE_VERSION, params, [pairs.key, enhanced.key])


def _truth_range(truth: Path | None, product_id: str) -> np.ndarray | None:
    if truth is None:
        return None
    frame = Path(truth) / "frames" / f"{product_id}.npz"
    if not frame.is_file():
        raise FileNotFoundError(f"{frame}: the truth has no frame for {product_id}")
    with np.load(frame, allow_pickle=False) as arrays:
        return arrays["range"]


def _rows(pair: list[dict], rig, rig_id: str, conf: LabelConfig, truth: Path | None) -> list[dict]:
    left, right = (decode_image(image) for image in pair)
    labelled = label_pair(left, right, rig, conf)
    n = len(labelled.xyz)
    ranges = np.linalg.norm(labelled.xyz - rig.left.center, axis=1)
    truth_range = _truth_range(truth, pair[0]["product_id"])
    if truth_range is not None:
        true_xyz, spread = true_points(labelled.px_left, truth_range, rig)
    else:
        true_xyz, spread = np.full((n, 3), np.nan), np.full(n, np.nan)
    pair_id = pair[0]["pair_id"]
    where = {name: pair[0][name] for name in PARTITIONS}
    split = split_of(pair_id)
    columns = {
        "x_left": labelled.px_left[:, 0],
        "y_left": labelled.px_left[:, 1],
        "x_right": labelled.px_right[:, 0],
        "y_right": labelled.px_right[:, 1],
        "x_m": labelled.xyz[:, 0],
        "y_m": labelled.xyz[:, 1],
        "z_m": labelled.xyz[:, 2],
        "range_m": ranges,
        "miss_m": labelled.miss_m,
        "truth_x_m": true_xyz[:, 0],
        "truth_y_m": true_xyz[:, 1],
        "truth_z_m": true_xyz[:, 2],
        "truth_spread_m": spread,
    }
    rows = []
    for k in range(n):
        row = {name: float(values[k]) for name, values in columns.items()}
        for name in ("truth_x_m", "truth_y_m", "truth_z_m", "truth_spread_m"):
            if np.isnan(row[name]):
                row[name] = None
        rows.append({"pair_id": pair_id, "split": split, "rig_id": rig_id, **row, **where})
    return rows


def run(
    conf: TrainingSetConfig,
    pairs: ArtifactRef,
    enhanced: ArtifactRef,
    store: ArtifactStore,
    truth: Path | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ArtifactRef:
    """The training set of the pairs of `enhanced`; returns at once if built before."""
    params = {**asdict(conf), "truth": truth_digest(truth)}
    key = artifact_key(STAGE, STAGE_VERSION, params, [pairs.key, enhanced.key])
    if store.exists(STAGE, key):
        return store.ref(STAGE, key)
    rigs = pair_rigs(store, pairs)
    rig_ids = {
        r["pair_id"]: r["rig_id"]
        for r in store.read_table(pairs, columns=["pair_id", "rig_id"]).to_pylist()
    }
    total = store.manifest(enhanced).rows // 2
    with store.writer(
        STAGE,
        TRAINING_SET,
        stage_version=STAGE_VERSION,
        params=params,
        inputs=[pairs, enhanced],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        rows: list[dict] = []
        for done, pair in enumerate(pairs_of(store, enhanced), 1):
            rig = rigs.get(pair[0]["pair_id"])
            if len(pair) == 2 and rig is not None:
                rows += _rows(pair, rig, rig_ids[pair[0]["pair_id"]], conf.core(), truth)
            if done % conf.chunk_pairs == 0:
                out.write(pa.Table.from_pylist(rows, schema=TRAINING_SET.schema))
                rows = []
                if progress:
                    progress(done, total)
        out.write(pa.Table.from_pylist(rows, schema=TRAINING_SET.schema))
    return out.ref


def _cache_key(context, parameters: dict) -> str:
    """The training set artifact key (tasks.caching)."""
    truth = Path(parameters["truth"]) if parameters["truth"] else None
    key = training_set_key(
        TrainingSetConfig(**parameters["conf"]),
        ArtifactRef.from_dict(parameters["pairs"]),
        ArtifactRef.from_dict(parameters["enhanced"]),
        truth,
    )
    return committed_cache_key(context, STAGE, key, parameters["store_uri"])


@task(
    name="training-set",
    cache_key_fn=_cache_key,
    persist_result=True,
    retries=2,
    retry_delay_seconds=[2, 10],
    retry_condition_fn=failed_on_io,
)
def build(conf: dict, pairs: dict, enhanced: dict, store_uri: str, truth: str | None) -> dict:
    """Prefect task: label the pairs' keypoints; returns the training set's reference."""
    ref = run(
        TrainingSetConfig(**conf),
        ArtifactRef.from_dict(pairs),
        ArtifactRef.from_dict(enhanced),
        open_store(store_uri),
        Path(truth) if truth else None,
        report_progress(STAGE),
    )
    return ref.to_dict()
