"""Stage 6, label: the distance network's training set from the enhanced pairs of a drop.

Whole-frame keypoints of every pair, CAHV-labelled on the pair's own camera models, split
by pair (no pair in two splits), written as one versioned `training_set` artifact. Given
a synthetic drop's truth folder, each keypoint also carries its true point, for evaluation
only; the folder enters the key through a digest of its options file, not its path.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from rovervision.training_set import LabelConfig, label_pair, split_of, true_points
from schemas import TRAINING_SET, ArtifactRef, artifact_key
from storage import IMAGE_PARTITIONS, ArtifactStore
from tasks._stage import Inputs, Progress, Stage, StageResult
from tasks.stage_inputs import decode_image, pair_rigs, pairs_of, rig_ids

STAGE = "training_set"
STAGE_VERSION = 1


@dataclass(frozen=True)
class TrainingSetConfig:
    """The core's labelling parameters and pairs per chunk (all in the key)."""

    label: LabelConfig = field(default_factory=LabelConfig)
    chunk_pairs: int = 8

    def key_params(self, truth: str | None) -> dict:
        return {**asdict(self.label), "chunk_pairs": self.chunk_pairs, "truth": truth_digest(truth)}


def truth_digest(truth: str | Path | None) -> str | None:
    """What identifies a synthetic drop's truth: the sha256 of its options file."""
    if truth is None:
        return None
    options = Path(truth) / "options.json"
    if not options.is_file():
        raise FileNotFoundError(f"{truth}: no options.json (a `rover-vision synth` truth folder?)")
    return hashlib.sha256(options.read_bytes()).hexdigest()


def key(conf: TrainingSetConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The training set's key: the labelling config, the truth's digest and the inputs."""
    input_keys = [inputs["pairs"].key, inputs["enhanced"].key]
    return artifact_key(STAGE, STAGE_VERSION, conf.key_params(inputs.get("truth")), input_keys)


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
    where = {name: pair[0][name] for name in IMAGE_PARTITIONS}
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


def _result(training_set: ArtifactRef, *, reused: bool) -> StageResult:
    return StageResult({"training_set": training_set}, {"keypoints": training_set.rows}, reused)


def run(
    conf: TrainingSetConfig,
    inputs: Inputs,
    store: ArtifactStore,
    progress: Progress | None = None,
) -> StageResult:
    """The training set of the enhanced pairs (`inputs["truth"]`: a synthetic drop's truth
    folder, or None); returns at once if built before."""
    pairs, enhanced = inputs["pairs"], inputs["enhanced"]
    truth = Path(inputs["truth"]) if inputs.get("truth") else None
    params = conf.key_params(inputs.get("truth"))
    training_set_key = artifact_key(STAGE, STAGE_VERSION, params, [pairs.key, enhanced.key])
    if store.exists(STAGE, training_set_key):
        return _result(store.ref(STAGE, training_set_key), reused=True)
    rigs = pair_rigs(store, pairs)
    pair_rig_ids = rig_ids(store, pairs)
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
                rows += _rows(pair, rig, pair_rig_ids[pair[0]["pair_id"]], conf.label, truth)
            if done % conf.chunk_pairs == 0:
                out.write(pa.Table.from_pylist(rows, schema=TRAINING_SET.schema))
                rows = []
                if progress:
                    progress(done, total)
        out.write(pa.Table.from_pylist(rows, schema=TRAINING_SET.schema))
    return _result(out.ref, reused=False)


stage = Stage(STAGE, TrainingSetConfig, ("pairs", "enhanced", "truth"), run, key)
