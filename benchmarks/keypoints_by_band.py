"""Keypoints per range band: how many of the distance network's keypoints lie at each range,
and whether real lunar frames spread their features down the image as the synthetic ones do.

    python benchmarks/keypoints_by_band.py [--drop D] [--frames 4] [--seed 4400] [--change DIR]

(a) The training-set path (the ingest, enhance and training-set stages, each its `run` on a
local store, no Prefect) on a synthetic drop: per band of true range from the left camera
centre, the keypoints a pair, as `rover-vision eval-distances` bands them (a keypoint on a
depth edge has no true range and is in no band). `--drop` is a drop with its truth; else one
site of `--frames` pairs is rendered `--supersample` with `--seed` into a temporary folder.

(b) SIFT keypoints (OpenCV's defaults) per band of image rows, on the Chang'e-3/4 images of
`--change` (default: the valid split of the shared real data) and on the drop's left images,
both grey, at the Chang'e export's 432x432 and CLAHE-enhanced as the pipeline enhances. The
Chang'e images have no range, so rows stand in for it: looking out over the ground, the rows
from the horizon (the first lit row under the black sky, or the top row where no sky is in
the frame) down to the bottom run from far to near. The rows are cut into `--row-bands` equal
bands of that span; for the synthetic frames the true range at their keypoints says what range
each row band holds.
"""

from __future__ import annotations

import argparse
import platform
import tempfile
from datetime import date
from pathlib import Path

import cv2
import numpy as np

from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks import enhance, ingest, training_set
from roverpipeline.tasks.readers import set_rig
from rovervision.distance_metrics import RANGE_BANDS_M, in_band
from rovervision.enhance import clahe
from rovervision.training_set import off_edges

CHANGE = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "chandai_lunar_scene_coco"
SIZE = 432  # the Chang'e export's images are 432x432
SKY_GREY = 24  # a row whose 90th percentile grey is under this is black sky
SOURCES = {"PCAML": "PanCam", "C3_TCAM": "TCAM", "chang4": "CE-4"}


def training_keypoints(root: Path, store_dir: Path) -> tuple[list[str], np.ndarray]:
    """Each training-set keypoint's pair and true range (NaN on a depth edge or without a
    truth), from the stages that build the distance network's training set."""
    store = open_store(str(store_dir))
    made = {"drop": str(root), "truth": str(root / "truth")}
    for stage, conf in (
        (ingest, ingest.IngestConfig()),
        (enhance, enhance.EnhanceConfig()),
        (training_set, training_set.TrainingSetConfig()),
    ):
        made.update(stage.stage.execute(conf, made, store).outputs)
    ref = made["training_set"]
    columns = ["pair_id", "rig_id", "truth_x_m", "truth_y_m", "truth_z_m", "truth_jump_m"]
    rows = store.read_table(ref, columns=columns).to_pylist()
    origin = set_rig(store, ref, rows[0]["rig_id"]).left.center
    truth = np.array([[r[f"truth_{c}_m"] for c in "xyz"] for r in rows], float)
    jump = np.array([r["truth_jump_m"] for r in rows], float)
    truth = off_edges(truth, jump, origin)  # as eval-distances leaves them out
    true_range = np.linalg.norm(truth - origin, axis=1)
    return [r["pair_id"] for r in rows], true_range


def print_range_table(pair_ids: list[str], true_range: np.ndarray) -> None:
    """Keypoints a pair per band of true range, with the spread over pairs."""
    pairs = sorted(set(pair_ids))
    of_pair = np.array([pairs.index(p) for p in pair_ids])
    rows = [("under 1", np.isfinite(true_range) & (true_range < 1.0))]
    rows += [
        (f"{lo:g}-{hi:g}", in_band(true_range, (lo, hi), half_open=True))
        for lo, hi in RANGE_BANDS_M
    ]
    with np.errstate(invalid="ignore"):
        rows += [("20 and over", true_range >= RANGE_BANDS_M[-1][1])]
    rows += [("depth edge (no true range)", ~np.isfinite(true_range))]
    rows += [("all", np.ones(true_range.size, bool))]
    print(f"\n(a) training-set keypoints by true range, {len(pairs)} pairs\n")
    print("| true range m | keypoints a pair | fewest-most in a pair | share |")
    print("|---|---|---|---|")
    for label, picked in rows:
        counts = np.bincount(of_pair[picked], minlength=len(pairs))
        share = picked.sum() / true_range.size
        print(f"| {label} | {counts.mean():.0f} | {counts.min()}-{counts.max()} | {share:.1%} |")


def horizon_row(grey: np.ndarray, run: int = 5) -> int:
    """The first row of `run` lit rows in a row under the black sky (0 where no sky is in the
    frame): where the ground, and so the far field, begins."""
    lit = np.percentile(grey, 90, axis=1) >= SKY_GREY
    for row in range(lit.size - run + 1):
        if lit[row : row + run].all():
            return row
    return lit.size


def row_band_keypoints(grey: np.ndarray, n_bands: int) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints (x, y) of a grey 432x432 image, and each one's row band: 0 to
    n_bands - 1 from the horizon down, -1 above the horizon (the sky)."""
    keypoints = cv2.SIFT_create().detect(clahe(grey), None)
    xy = np.array([k.pt for k in keypoints], float).reshape(-1, 2)
    top = horizon_row(grey)
    span = max(grey.shape[0] - top, 1)
    band = np.floor((xy[:, 1] - top) / span * n_bands).astype(int).clip(-1, n_bands - 1)
    return xy, band


def change_images(folder: Path) -> list[tuple[str, np.ndarray]]:
    """The grey images of a Chang'e split, each with its source camera."""
    out = []
    for path in sorted(folder.glob("*.jpg")):
        source = next((v for k, v in SOURCES.items() if path.name.startswith(k)), "other")
        out.append((source, cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)))
    return out


def synthetic_lefts(root: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each left image of the drop at 432x432, with its true range map (full size)."""
    out = []
    for path in sorted(root.glob("nav/data/calibrated/*/*_ncl_*.png")):
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        with np.load(root / "truth" / "frames" / f"{path.stem}.npz") as truth:
            true_range = truth["range"]
        out.append((cv2.resize(image, (SIZE, SIZE), interpolation=cv2.INTER_AREA), true_range))
    return out


def print_row_table(
    synthetic: list[tuple[np.ndarray, np.ndarray]],
    change: list[tuple[str, np.ndarray]],
    n_bands: int,
) -> None:
    """Keypoints an image per row band, synthetic beside Chang'e, with the true range of the
    synthetic keypoints of each band and the Chang'e share per source camera."""
    synth_bands, synth_ranges = [], []
    for image, true_range in synthetic:
        xy, band = row_band_keypoints(image, n_bands)
        full = np.rint(xy * true_range.shape[0] / SIZE).astype(int).clip(0, true_range.shape[0] - 1)
        synth_bands.append(band)
        synth_ranges.append(true_range[full[:, 1], full[:, 0]])
    synth_band, synth_range = np.concatenate(synth_bands), np.concatenate(synth_ranges)
    change_band = [(source, row_band_keypoints(image, n_bands)[1]) for source, image in change]
    every = np.concatenate([band for _, band in change_band])
    sources = sorted({source for source, _ in change})
    with_sky = sum(horizon_row(image) > 0 for _, image in change)
    print(
        f"\n(b) SIFT keypoints by row band, {len(synthetic)} synthetic left images, "
        f"{len(change)} Chang'e images ({with_sky} with sky in the frame)\n"
    )
    header = (
        "| rows, horizon 0 to bottom 1 | synthetic a image | share | its true range m (median) "
    )
    header += "| Chang'e a image | share | " + " | ".join(f"{s} share" for s in sources) + " |"
    print(header)
    print("|---" * (6 + len(sources)) + "|")
    labels = ["sky (above the horizon)"]
    labels += [f"{k / n_bands:.1f}-{(k + 1) / n_bands:.1f}" for k in range(n_bands)]
    for band, label in zip(range(-1, n_bands), labels, strict=True):
        picked = synth_band == band
        ranges = synth_range[picked & np.isfinite(synth_range)]
        median = f"{np.median(ranges):.1f}" if ranges.size else "-"
        cells = [
            f"{picked.sum() / len(synthetic):.0f}",
            f"{picked.mean():.1%}",
            median,
            f"{(every == band).sum() / len(change):.0f}",
            f"{(every == band).mean():.1%}",
        ]
        for source in sources:
            of_source = np.concatenate([b for s, b in change_band if s == source])
            cells.append(f"{(of_source == band).mean():.1%}")
        print(f"| {label} | " + " | ".join(cells) + " |")
    print(
        f"| all | {synth_band.size / len(synthetic):.0f} | | | {every.size / len(change):.0f} |"
        + " |" * (1 + len(sources))
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--drop", type=Path, help="a synthetic drop (folder holding nav/, truth/)")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--seed", type=int, default=4400)
    parser.add_argument("--change", type=Path, default=CHANGE / "valid", help="Chang'e split")
    parser.add_argument("--row-bands", type=int, default=5)
    args = parser.parse_args()
    if args.change.name == "test":
        parser.error("the Chang'e test split is for final scores only; give train or valid")
    with tempfile.TemporaryDirectory(prefix="rv-keypoints-") as scratch:
        root = args.drop
        if root is None:
            root = Path(scratch) / "drop"
            options = SynthOptions(sites=1, frames=args.frames, seed=args.seed, supersample=True)
            print(f"rendering {args.frames} pairs, seed {args.seed}")
            generate(root, options)
        print_range_table(*training_keypoints(root, Path(scratch) / "store"))
        print_row_table(synthetic_lefts(root), change_images(args.change), args.row_bands)
    drop = args.drop or f"rendered, {args.frames} pairs, seed {args.seed}"
    print(f"\n{platform.machine()}, {date.today()}, drop: {drop}, Chang'e: {args.change.name}")


if __name__ == "__main__":
    main()
