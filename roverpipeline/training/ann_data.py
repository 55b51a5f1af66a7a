"""A distance network's training set as arrays, and a network's scores on it: what both the
training (torch) and the evaluation (onnxruntime only) read, so evaluating needs no torch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rovervision.camera import StereoRig
from rovervision.training_set import off_edges


@dataclass(frozen=True)
class Split:
    """Pixels (N, 4) and CAHV labels (N, 3) of one split."""

    pixels: np.ndarray
    xyz: np.ndarray


@dataclass(frozen=True)
class TrainingData:
    """A training-set artifact as arrays: splits, the rig, and (synthetic) true points."""

    splits: dict[str, Split]
    truth: dict[str, np.ndarray]  # split -> (N, 3) true points (NaN unknown or on an edge)
    rig: StereoRig
    rig_id: str


def load_training_data(store, ref, rig_id: str | None = None) -> TrainingData:
    """The splits of one training-set artifact, of `rig_id`'s pairs (None: the set must hold
    one rig only; a network serves one rig)."""
    from roverpipeline.tasks.readers import set_rig

    table = store.read_table(ref).to_pylist()
    rig_ids = {row["rig_id"] for row in table}
    if rig_id is None:
        if len(rig_ids) != 1:
            raise ValueError(
                f"training set {ref.key} holds {len(rig_ids)} rigs; train one network per rig"
            )
        (rig_id,) = rig_ids
    elif rig_id not in rig_ids:
        raise LookupError(f"training set {ref.key} holds no pair of rig {rig_id}")
    table = [row for row in table if row["rig_id"] == rig_id]
    rig = set_rig(store, ref, rig_id)  # the models of the set's own pairs of that rig

    def column(rows, names):
        return np.array(
            [[np.nan if r[n] is None else r[n] for n in names] for r in rows], float
        ).reshape(-1, len(names))

    splits, truth = {}, {}
    for name in ("train", "val", "test"):
        rows = [r for r in table if r["split"] == name]
        splits[name] = Split(
            column(rows, ["x_left", "y_left", "x_right", "y_right"]),
            column(rows, ["x_m", "y_m", "z_m"]),
        )
        true_xyz = column(rows, ["truth_x_m", "truth_y_m", "truth_z_m"])
        truth[name] = off_edges(true_xyz, column(rows, ["truth_jump_m"])[:, 0], rig.left.center)
    return TrainingData(splits, truth, rig, rig_id)


def score_network(network, data: TrainingData, split: str = "test") -> dict:
    """A trained network on one split, in the 1-10 m band: against the CAHV labels and,
    where the training set carries them, against the true points (depth edges left out)."""
    from rovervision.distance_metrics import distance_errors, summary_cm

    part = data.splits[split]
    origin = data.rig.left.center
    predicted = network.predict(part.pixels[:, :2], part.pixels[:, 2:])
    truth = data.truth[split]
    return {
        "vs_cahv": summary_cm(distance_errors(predicted, part.xyz, origin)),
        "vs_truth": summary_cm(distance_errors(predicted, truth, origin)),
        "cahv_vs_truth": summary_cm(distance_errors(part.xyz, truth, origin)),
    }
