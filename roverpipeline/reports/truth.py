"""The run's object distances against a synthetic drop's truth, and the two figures of them.

Each object is tied to a true object much as `training.eval_distances.object_scores` ties it
(the instance under most of its left keypoints, with that instance's median true range in the
left image), with one difference: keypoints on the bare ground are not counted. A box's
keypoints include its margin, and in small frames most fall on the regolith around the
object, which would leave most objects tied to nothing. `object_scores` returns each object's
relative error and true range, and a figure needs its measured distance too, so the pairing is
done here.
"""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from rovervision.distance_metrics import BAND_M


@dataclass(frozen=True)
class TrueDistance:
    """One object of the run with the distance the truth gives it."""

    pair_id: str
    object: int
    cls: str
    method: str
    range_m: float
    true_range_m: float

    @property
    def relative_error(self) -> float:
        return abs(self.range_m - self.true_range_m) / self.true_range_m


def _truth_objects(truth: Path) -> dict[tuple[str, int], float]:
    path = truth / "objects.parquet"
    if not path.is_file():
        raise ValueError(f"{path}: no such file (a synthetic drop's truth folder holds it)")
    try:
        table = pq.read_table(path, columns=["left_product", "instance_id", "left_median_range_m"])
    except (pa.ArrowInvalid, KeyError, OSError) as err:
        raise ValueError(f"{path}: not a truth objects table ({err})") from None
    return {
        (r["left_product"], r["instance_id"]): r["left_median_range_m"]
        for r in table.to_pylist()
        if r["left_median_range_m"] is not None
    }


def _instances(truth: Path, product: str) -> np.ndarray:
    path = truth / "frames" / f"{product}.npz"
    if not path.is_file():
        raise ValueError(f"{path}: no such file; is {truth} the truth of this drop?")
    try:
        with np.load(path, allow_pickle=False) as arrays:
            return arrays["instance"]
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as err:
        raise ValueError(f"{path}: not a truth frame with an instance map ({err})") from None


def _left_product(row: dict) -> str:
    return row["pair_id"].split(".v")[0]


def _instance_maps(
    truth: Path, objects: list[dict], keypoints: Mapping[tuple[str, int], list]
) -> dict[str, np.ndarray]:
    """The instance map of each left product an object with keypoints lies in, loaded two
    at a time (their decompression lets go of the GIL)."""
    products = sorted(
        {_left_product(r) for r in objects if keypoints.get((r["pair_id"], r["object"]))}
    )
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip(products, pool.map(partial(_instances, truth), products), strict=True))


def true_distances(
    objects: list[dict], matches: list[dict], truth: str | Path
) -> list[TrueDistance]:
    """The objects (rows of the objects table) tied to a true object, with both distances;
    objects with no keypoint on a true object, or on one the truth gives no left-image range,
    are left out."""
    truth = Path(truth)
    if not truth.is_dir():
        raise ValueError(f"{truth}: no such truth folder")
    ranges = _truth_objects(truth)
    keypoints: dict[tuple[str, int], list[tuple[float, float]]] = {}
    for row in matches:
        keypoints.setdefault((row["pair_id"], row["object"]), []).append(
            (row["x_left"], row["y_left"])
        )
    masks = _instance_maps(truth, objects, keypoints)
    found = []
    for row in objects:
        left_product = _left_product(row)
        points = keypoints.get((row["pair_id"], row["object"]))
        if not points:
            continue
        mask = masks[left_product]
        xy = np.rint(np.array(points)).astype(int)
        xy[:, 0] = xy[:, 0].clip(0, mask.shape[1] - 1)
        xy[:, 1] = xy[:, 1].clip(0, mask.shape[0] - 1)
        under = mask[xy[:, 1], xy[:, 0]]
        ids, counts = np.unique(under[under != 0], return_counts=True)  # 0: the ground
        if ids.size == 0:
            continue
        true_range = ranges.get((left_product, int(ids[np.argmax(counts)])))
        if true_range is None or not np.isfinite(row["range_m"]):
            continue
        found.append(
            TrueDistance(
                row["pair_id"],
                row["object"],
                row["class"],
                row["method"],
                float(row["range_m"]),
                float(true_range),
            )
        )
    return found


def in_band(found: list[TrueDistance]) -> list[TrueDistance]:
    """The objects whose true distance is in the band the paper scores (1-10 m)."""
    return [d for d in found if BAND_M[0] <= d.true_range_m <= BAND_M[1]]


def _png(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    return buffer.getvalue()


def _axes(size: tuple[float, float]):
    # imported here: matplotlib is slow to import and only these figures use it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(figure)
    # fixed margins that hold the axis labels: matplotlib's tight layout measured every text
    # again, a third of each figure's time
    figure.subplots_adjust(left=0.13, right=0.97, bottom=0.1, top=0.93)
    return figure, figure.add_subplot()


def measured_vs_true_png(found: list[TrueDistance]) -> bytes:
    """Each object's measured distance against its true one, by method, with the identity."""
    figure, axes = _axes((5.6, 5.0))
    for method in sorted({d.method for d in found}):
        chosen = [d for d in found if d.method == method]
        axes.scatter(
            [d.true_range_m for d in chosen], [d.range_m for d in chosen], s=14, label=method
        )
    top = max([d.true_range_m for d in found] + [d.range_m for d in found] + [1.0]) * 1.05
    axes.plot([0, top], [0, top], color="black", linewidth=0.8, label="identity")
    axes.set_xlim(0, top)
    axes.set_ylim(0, top)
    axes.set_xlabel("true distance (m)")
    axes.set_ylabel("measured distance (m)")
    axes.set_title("objects: measured against true distance")
    axes.legend()
    return _png(figure)


def error_by_distance_png(found: list[TrueDistance]) -> bytes:
    """Each object's relative distance error (%) against its true distance, the scored
    1-10 m band shaded."""
    figure, axes = _axes((5.6, 5.0))
    axes.axvspan(*BAND_M, color="#dfe8f1", label=f"scored band {BAND_M[0]:g}-{BAND_M[1]:g} m")
    for method in sorted({d.method for d in found}):
        chosen = [d for d in found if d.method == method]
        axes.scatter(
            [d.true_range_m for d in chosen],
            [d.relative_error * 100 for d in chosen],
            s=14,
            label=method,
        )
    axes.set_xlabel("true distance (m)")
    axes.set_ylabel("|measured - true| / true (%)")
    axes.set_title("objects: relative distance error")
    axes.set_ylim(bottom=0)
    axes.legend()
    return _png(figure)


def truth_beside(drop: str) -> str | None:
    """The truth folder of a synthetic drop (`truth/` beside its `nav/`, as `rover-vision
    synth` writes it), or None: a real drop, or one on S3, has no truth to show."""
    if "://" in drop:
        return None
    root = Path(drop)
    if root.name == "nav":
        root = root.parent
    truth = root / "truth"
    return str(truth) if (truth / "objects.parquet").is_file() else None
