"""Scoring the distance methods on a synthetic drop's held-out pairs, as the paper does and
against the truth: per keypoint (the training set's test split) and per object (the
nightly flow's objects table, each object tied to the truth instance most of its keypoints
fall on), in the 1-10 m band and per band of true range beside the rig's stereo limit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import ArtifactStore
from roverpipeline.training.ann_data import Split, TrainingData, load_training_data
from rovervision.camera import StereoRig
from rovervision.distance_metrics import (
    BAND_M,
    RANGE_BANDS_M,
    SIGMA_D_PX,
    in_band,
    range_errors,
    ranges,
    stereo_limit_m,
    summary_cm,
)
from rovervision.distance_net import DistanceNetwork


def _joined(data: TrainingData, splits: tuple[str, ...]) -> tuple[Split, np.ndarray]:
    return (
        Split(
            np.concatenate([data.splits[s].pixels for s in splits]),
            np.concatenate([data.splits[s].xyz for s in splits]),
        ),
        np.concatenate([data.truth[s] for s in splits]),
    )


def keypoint_scores(
    data: TrainingData, networks: dict[str, DistanceNetwork], splits: tuple[str, ...]
) -> dict:
    """Per keypoint of `splits`: each network against CAHV and truth, CAHV against truth.
    `per_point` holds every keypoint's error (NaN where unknown), so the range bands can
    pick theirs by true range; `errors` are those the paper's 1-10 m figures use, each
    picked by its own reference's range."""
    test, truth = _joined(data, splits)  # truth: NaN on depth edges
    origin = data.rig.left.center
    true_range, cahv_range = ranges(truth, origin), ranges(test.xyz, origin)
    cahv_vs_truth = range_errors(test.xyz, truth, origin)
    per_point = {"cahv_vs_truth": cahv_vs_truth, "cahv_vs_truth_pct": cahv_vs_truth / true_range}
    banded_by = {"cahv_vs_truth": true_range, "cahv_vs_truth_pct": true_range}
    predicted = {}
    for name, network in networks.items():
        predicted[name] = network.predict(test.pixels[:, :2], test.pixels[:, 2:])
        per_point[f"{name}_vs_cahv"] = range_errors(predicted[name], test.xyz, origin)
        per_point[f"{name}_vs_truth"] = range_errors(predicted[name], truth, origin)
        banded_by |= {f"{name}_vs_cahv": cahv_range, f"{name}_vs_truth": true_range}
    errors = {
        key: values[in_band(banded_by[key], BAND_M) & np.isfinite(values)]
        for key, values in per_point.items()
    }
    return {
        "errors": errors,
        "per_point": per_point,
        "true_range": true_range,
        "predicted": predicted,
        "truth": truth,
    }


def object_scores(
    store: ArtifactStore, objects: ArtifactRef, matches: ArtifactRef, truth: Path, pairs: set[str]
) -> tuple[np.ndarray, np.ndarray]:
    """Relative range error (fraction) and true median range (m) of each object of `pairs`
    tied to a truth object, at any range (the bands pick theirs): the truth object is the
    instance under most of its left keypoints."""
    products = {}
    for row in pq.read_table(truth / "objects.parquet").to_pylist():
        products[(row["left_product"], row["instance_id"])] = row["left_median_range_m"]
    keypoints: dict[tuple[str, int], list[tuple[float, float]]] = {}
    for row in store.read_table(matches).to_pylist():
        if row["pair_id"] in pairs:
            keypoints.setdefault((row["pair_id"], row["object"]), []).append(
                (row["x_left"], row["y_left"])
            )
    errors, true_ranges = [], []
    masks: dict[str, np.ndarray] = {}
    for row in store.read_table(objects).to_pylist():
        if row["pair_id"] not in pairs:
            continue
        left_product = row["pair_id"].split(".v")[0]
        if left_product not in masks:
            with np.load(truth / "frames" / f"{left_product}.npz", allow_pickle=False) as arrays:
                masks[left_product] = arrays["instance"]
        mask = masks[left_product]
        xy = np.rint(np.array(keypoints[(row["pair_id"], row["object"])])).astype(int)
        xy[:, 0] = xy[:, 0].clip(0, mask.shape[1] - 1)
        xy[:, 1] = xy[:, 1].clip(0, mask.shape[0] - 1)
        ids, counts = np.unique(mask[xy[:, 1], xy[:, 0]], return_counts=True)
        instance = int(ids[np.argmax(counts)])
        true_range = products.get((left_product, instance))
        if instance == 0 or true_range is None:
            continue
        errors.append(abs(row["range_m"] - true_range) / true_range)
        true_ranges.append(true_range)
    return np.array(errors, float), np.array(true_ranges, float)


class NoHeldOutPairs(ValueError):
    """No pair of the training set is in the splits to score: there is nothing to score."""

    def __init__(self, splits: tuple[str, ...], n_pairs: int) -> None:
        super().__init__(f"none of its {n_pairs} pair(s) is in the {'/'.join(splits)} split")


def _held_out_pairs(
    store: ArtifactStore, training_set: ArtifactRef, splits: tuple[str, ...]
) -> set[str]:
    """The pair ids of `splits`; refused where there is none."""
    rows = store.read_table(training_set, columns=["pair_id", "split"]).to_pylist()
    held_out = {r["pair_id"] for r in rows if r["split"] in splits}
    if not held_out:
        raise NoHeldOutPairs(splits, len({r["pair_id"] for r in rows}))
    return held_out


def _median_pct(fractions: np.ndarray) -> float | None:
    """The median of `fractions` in percent, None where there is none."""
    return float(np.median(fractions) * 100) if fractions.size else None


# Each band's median and the per-keypoint errors it is taken of (metres or fractions, so
# x100 gives its cm or %).
BAND_FIGURES = {
    "paper_vs_cahv_median_cm": "paper_vs_cahv",
    "physics_vs_cahv_median_cm": "physics_vs_cahv",
    "cahv_vs_truth_median_cm": "cahv_vs_truth",
    "paper_vs_truth_median_cm": "paper_vs_truth",
    "physics_vs_truth_median_cm": "physics_vs_truth",
    "cahv_vs_truth_median_pct": "cahv_vs_truth_pct",
}


def _median_of(values: np.ndarray, picked: np.ndarray) -> float | None:
    """The median of the finite `values` where `picked`, x100 (cm or %); None (null in the
    JSON, which holds no NaN) where there is none."""
    values = values[picked & np.isfinite(values)]
    return float(np.median(values) * 100) if values.size else None


def range_bands(
    per_point: dict[str, np.ndarray],
    true_range: np.ndarray,
    objects: tuple[np.ndarray, np.ndarray],
    rig: StereoRig,
    bands: tuple[tuple[float, float], ...] = RANGE_BANDS_M,
    sigma_d_px: float = SIGMA_D_PX,
) -> list[dict]:
    """The figures per band of true range (each band [lo, hi), so no keypoint is in two),
    with the counts they rest on and the rig's stereo limit at the band's two edges: the
    1-10 m medians are mostly those of the near keypoints. Keypoints of unknown true range
    (on a depth edge) are in no band; objects go by their true median range."""
    object_errors, object_ranges = objects
    out = []
    for band in bands:
        keypoints = in_band(true_range, band, half_open=True)
        tied = in_band(object_ranges, band, half_open=True)
        entry: dict = {"band_m": list(band), "n_points": int(keypoints.sum())}
        for key, name in BAND_FIGURES.items():
            entry[key] = _median_of(per_point[name], keypoints)
        entry["objects_vs_truth_median_pct"] = _median_of(object_errors, tied)
        entry["n_objects"] = int(tied.sum())
        limit_cm = 100 * stereo_limit_m(rig, np.array(band), sigma_d_px)
        entry["stereo_limit_cm_at_edges"] = [float(v) for v in limit_cm]
        out.append(entry)
    return out


def evaluate(
    store: ArtifactStore,
    training_set: ArtifactRef,
    objects: ArtifactRef,
    matches: ArtifactRef,
    truth: Path,
    networks: dict[str, Path],
    splits: tuple[str, ...] = ("test",),
) -> tuple[dict, dict]:
    """The issue's JSON figures, 1-10 m and per range band (`bands`), and the arrays the
    plots are drawn from. `splits` are the held-out pairs: the test split of a drop the
    networks were trained on, or every split of a drop they never saw; a training set with
    no pair in them is refused (NoHeldOutPairs)."""
    test_pairs = _held_out_pairs(store, training_set, splits)
    data = load_training_data(store, training_set)
    loaded = {name: DistanceNetwork(path) for name, path in networks.items()}
    for name, network in loaded.items():
        if network.rig_id != data.rig_id:
            raise ValueError(
                f"{networks[name]}: trained for rig {network.rig_id}, not {data.rig_id}"
            )
    points = keypoint_scores(data, loaded, splits)
    errors = points["errors"]
    tied = object_scores(store, objects, matches, truth, test_pairs)
    per_object = tied[0][in_band(tied[1], BAND_M)]
    summary = {
        "paper_vs_cahv_median_cm": summary_cm(errors["paper_vs_cahv"])["median_cm"],
        "paper_vs_cahv_iqr_cm": summary_cm(errors["paper_vs_cahv"])["iqr_cm"],
        "physics_vs_cahv_median_cm": summary_cm(errors["physics_vs_cahv"])["median_cm"],
        "cahv_vs_truth_median_cm": summary_cm(errors["cahv_vs_truth"])["median_cm"],
        "cahv_vs_truth_median_pct": _median_pct(errors["cahv_vs_truth_pct"]),
        "paper_vs_truth_median_cm": summary_cm(errors["paper_vs_truth"])["median_cm"],
        "physics_vs_truth_median_cm": summary_cm(errors["physics_vs_truth"])["median_cm"],
        "objects_vs_truth_median_pct": _median_pct(per_object),
        "n_points": int(errors["paper_vs_cahv"].size),
        "n_objects": int(per_object.size),
        "held_out_pairs": len(test_pairs),
        "splits": list(splits),
        "band_m": list(BAND_M),
        "sigma_d_px": SIGMA_D_PX,
        "bands": range_bands(points["per_point"], points["true_range"], tied, data.rig),
    }
    arrays = {
        "cahv": _joined(data, splits)[0].xyz,
        "truth": points["truth"],
        "origin": data.rig.left.center,
        **{f"{name}": values for name, values in points["predicted"].items()},
    }
    return summary, arrays
