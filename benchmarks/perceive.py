"""The onboard chain on one thread: median milliseconds per stage and per 1024x1024 pair
(CLAHE, detect, match, triangulate), beside the naive chain a user would write first
(SIFT on both whole frames, matches kept inside the boxes, a per-point triangulation loop),
in the same run on the same pairs; then triangulation throughput in points per second:
CAHV vectorized, the distance networks through onnxruntime, the per-point loop, OpenCV.

    python benchmarks/perceive.py [--pairs 4] [--runs 5] [--seed 5] [--detector M ...]

The pairs are a synthetic drop's (ISRO rig; `--seed` draws another site); our chain runs
with each shipped detector build (the int8 flight build and the float model, and each
`--detector` given), each warm, pair after pair as onboard; the naive chain runs once a pair,
with the float model, between the rounds of ours so that both see the same load. Each stage
is broken down into the steps `perceive_pair` profiles (their milliseconds and calls a pair;
SIFT's one call split into keypoints and descriptors by timing keypoints alone on the same
crops), and each chain's objects are checked against the nightly stages' functions, with
the sum of their ranges for comparing versions. The ratio to the naive chain is given on
wall time and on CPU time, which the other jobs of a shared machine disturb less.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy loads its BLAS
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from roverpipeline.synth.generate import SynthOptions, generate
from rovervision.camera import StereoRig, read_model, triangulate
from rovervision.detect import Detector, DetectorConfig
from rovervision.distance_net import DistanceNetwork
from rovervision.distances import CahvLeastSquares, object_distances
from rovervision.enhance import clahe
from rovervision.match import STEP_SIFT, MatchConfig, box_crop, geometric_inliers, match_objects
from rovervision.perceive import STAGES, Perception, perceive_pair
from rovervision.shipped import DETECTOR, DETECTOR_FLIGHT, shipped_model

sys.path.insert(0, str(Path(__file__).resolve().parent))
from camera import loop_triangulate

NAIVE = "naive, float detector"


def naive_pair(left, right, rig: StereoRig, detector: Detector) -> dict[str, float]:
    """The same science the obvious way; milliseconds per step."""
    times = {}
    start = time.perf_counter()
    enhanced = [clahe(image) for image in (left, right)]
    boxes = detector.detect(enhanced)
    times["enhance + detect"] = time.perf_counter()
    sift = cv2.SIFT_create()
    (kl, dl), (kr, dr) = (sift.detectAndCompute(image, None) for image in enhanced)
    found = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True).match(dl, dr)
    pl = np.array([kl[m.queryIdx].pt for m in found])
    pr = np.array([kr[m.trainIdx].pt for m in found])
    inside = np.zeros(len(pl), bool)
    for d in boxes[0]:
        inside |= (pl[:, 0] >= d.x0) & (pl[:, 0] <= d.x1) & (pl[:, 1] >= d.y0) & (pl[:, 1] <= d.y1)
    pl, pr = pl[inside], pr[inside]
    good = geometric_inliers(rig, pl, pr, MatchConfig())
    times["match"] = time.perf_counter()
    loop_triangulate(rig.left, rig.right, pl[good], pr[good])
    times["triangulate"] = time.perf_counter()
    out, previous = {}, start
    for step, stamp in times.items():
        out[step] = (stamp - previous) * 1e3
        previous = stamp
    out["pair"] = (previous - start) * 1e3
    return out


def sift_split(pairs, detector: Detector, conf: MatchConfig) -> float:
    """The share of SIFT's time that goes to descriptors, on the box crops of these pairs:
    the chain makes one OpenCV call for both, so keypoints alone are timed beside it."""
    sift = cv2.SIFT_create(nfeatures=conf.max_keypoints, enable_precise_upscale=True)
    crops = []
    for left, right in pairs:
        enhanced = [clahe(image) for image in (left, right)]
        for image, boxes in zip(enhanced, detector.detect(enhanced), strict=True):
            crops += [c for c in (box_crop(image, d.box, conf) for d in boxes) if c is not None]
    seconds = {}
    for name, call in (("both", sift.detectAndCompute), ("keypoints", sift.detect)):
        runs = []
        for _ in range(3):
            start = time.perf_counter()
            for crop in crops:
                call(crop.pixels, None)
            runs.append(time.perf_counter() - start)
        seconds[name] = min(runs)
    return 1.0 - seconds["keypoints"] / seconds["both"]


def reference_objects(left, right, rig: StereoRig, detector: Detector) -> list:
    """The objects table as the nightly stages' own functions make it, one after the other:
    what the onboard chain must give, however it gets there."""
    enhanced = [clahe(image) for image in (left, right)]
    boxes = detector.detect(enhanced)
    matches = match_objects(*enhanced, *boxes, rig)
    return object_distances(matches.objects, *boxes, rig, CahvLeastSquares(rig))


def same_objects(found: list, want: list) -> bool:
    """The same objects (boxes, class, keypoints) at ranges within 0.1 % of each other."""
    return len(found) == len(want) and all(
        (a.left, a.right, a.cls, a.n_keypoints) == (b.left, b.right, b.cls, b.n_keypoints)
        and abs(a.range_m - b.range_m) <= 1e-3 * b.range_m
        for a, b in zip(found, want, strict=True)
    )


def fingerprint(runs: list[Perception], pairs: int) -> str:
    """The sum of the first run's object ranges over the pairs: one figure that another
    version's run on the same seed must repeat (to the 0.1 % the objects table allows)."""
    return f"{sum(o.range_m for r in runs[:pairs] for o in r.objects):.3f}"


def profile_rows(results: list[Perception], descriptor_share: float) -> list[tuple[str, str, str]]:
    """(step, median ms a pair, calls a pair) for each stage, then each step of it; SIFT's
    time split into keypoints and descriptors by the share measured apart."""
    rows = []
    for stage in (*STAGES, "pair"):
        rows.append((stage, statistics.median(r.milliseconds[stage] for r in results), ""))
        for step in dict.fromkeys(s for r in results for s in r.steps):
            if not step.startswith(f"{stage}:"):
                continue
            ms = statistics.median(r.steps[step].ms if step in r.steps else 0.0 for r in results)
            calls = statistics.median(
                r.steps[step].calls if step in r.steps else 0 for r in results
            )
            if step == STEP_SIFT:
                for part, share in (
                    ("keypoints", 1 - descriptor_share),
                    ("descriptors", descriptor_share),
                ):
                    rows.append((f"  match: SIFT {part}", ms * share, f"{calls:g}"))
            else:
                rows.append((f"  {step}", ms, f"{calls:g}"))
    return [(name, f"{ms:.1f}", calls) for name, ms, calls in rows]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--seed", type=int, default=5, help="the synthetic drop's seed")
    parser.add_argument(
        "--detector",
        type=Path,
        action="append",
        default=[],
        help="another detector build to time in the chain (repeatable)",
    )
    args = parser.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as root:
        generate(Path(root), SynthOptions(sites=1, frames=args.pairs, seed=args.seed))
        calibrated = Path(root) / "nav" / "data" / "calibrated"
        lefts = sorted(calibrated.rglob("*_ncl_*.png"))
        rights = sorted(calibrated.rglob("*_ncr_*.png"))
        pairs = [
            [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in pair]
            for pair in zip(lefts, rights, strict=True)
        ]
        calibration = Path(root) / "nav" / "calibration"
        rig = StereoRig(
            read_model(calibration / "ch3_nav_left_cahv.txt", units="mm"),
            read_model(calibration / "ch3_nav_right_cahv.txt", units="mm"),
        )
    chains = {
        "int8 detector": Detector(shipped_model(DETECTOR_FLIGHT), DetectorConfig(threads=1)),
        "float detector": Detector(shipped_model(DETECTOR), DetectorConfig(threads=1)),
    }
    for path in args.detector:
        chains[path.name] = Detector(path, DetectorConfig(threads=1))
    float_detector = chains["float detector"]
    results: dict[str, list[Perception]] = {name: [] for name in chains}
    cpu_ms: dict[str, list[float]] = {name: [] for name in [*chains, NAIVE]}
    naive: dict[str, list[float]] = {}
    for detector in chains.values():
        perceive_pair(*pairs[0], rig, detector)  # warm
    # The naive chain (seconds a pair) runs once a pair, between the rounds of ours: the
    # machine's load drifts over minutes, and a ratio of medians taken apart measures it.
    for round_ in range(max(args.runs, len(pairs))):
        if round_ < args.runs:
            for name, detector in chains.items():
                for left, right in pairs:  # pair after pair, as onboard
                    start = time.process_time()
                    results[name].append(perceive_pair(left, right, rig, detector))
                    cpu_ms[name].append((time.process_time() - start) * 1e3)
        if round_ < len(pairs):
            start = time.process_time()
            for step, ms in naive_pair(*pairs[round_], rig, float_detector).items():
                naive.setdefault(step, []).append(ms)
            cpu_ms[NAIVE].append((time.process_time() - start) * 1e3)
    same = {  # the first round's objects of each pair
        name: all(
            same_objects(r.objects, reference_objects(*pair, rig, chains[name]))
            for r, pair in zip(runs[: len(pairs)], pairs, strict=True)
        )
        for name, runs in results.items()
    }
    naive_ms = statistics.median(naive["pair"])
    share = sift_split(pairs, chains["int8 detector"], MatchConfig())
    title = (
        f"one thread, {len(pairs)} pairs (seed {args.seed}), median ms a pair "
        f"({args.runs} runs of ours, one of the naive chain)"
    )
    table = Table(title=title)
    table.add_column("chain")
    table.add_column("stage / step", no_wrap=True)
    table.add_column("median ms", justify="right")
    table.add_column("calls", justify="right")
    for name, runs in results.items():
        for step, ms, calls in profile_rows(runs, share):
            table.add_row(f"ours, {name}", step, ms, calls)
        pair_ms = statistics.median(r.milliseconds["pair"] for r in runs)
        per_pair = sum(len(r.objects) for r in runs) / len(runs)
        table.add_row(f"ours, {name}", "objects a pair", f"{per_pair:.1f}", "")
        verdict = "same as the nightly functions'" if same[name] else "DIFFER from the nightly's"
        table.add_row(f"ours, {name}", "objects, ranges", verdict, "")
        table.add_row(
            f"ours, {name}", "objects' ranges summed, m", fingerprint(runs, len(pairs)), ""
        )
        table.add_row(f"ours, {name}", "naive / ours", f"{naive_ms / pair_ms:.0f}x", "")
        cpu_ratio = statistics.median(cpu_ms[NAIVE]) / statistics.median(cpu_ms[name])
        table.add_row(f"ours, {name}", "naive / ours, CPU time", f"{cpu_ratio:.0f}x", "")
    for step, values in naive.items():
        table.add_row(NAIVE, step, f"{statistics.median(values):.1f}", "")
    Console().print(table)
    Console().print(throughput(rig))


def throughput(rig: StereoRig, n: int = 200_000, loop_n: int = 10_000) -> Table:
    """Points per second of each way to triangulate, on points 1-10 m ahead of the rig."""
    rng = np.random.default_rng(0)
    origins, directions = rig.left.unproject(rng.uniform(0, 1023, (n, 2)))
    points = origins + rng.uniform(1.0, 10.0, (n, 1)) * directions
    pl, pr = rig.left.project(points), rig.right.project(points)
    ways = {
        "CAHV least squares, vectorized": (lambda: triangulate(rig.left, rig.right, pl, pr), n),
        "per-point Python loop": (
            lambda: loop_triangulate(rig.left, rig.right, pl[:loop_n], pr[:loop_n]),
            loop_n,
        ),
    }
    pml, pmr = rig.left.projection_matrix(), rig.right.projection_matrix()
    xl, xr = np.ascontiguousarray(pl.T), np.ascontiguousarray(pr.T)
    ways["cv2.triangulatePoints (3x4)"] = (lambda: cv2.triangulatePoints(pml, pmr, xl, xr), n)
    for name in ("distance-paper.onnx", "distance-physics.onnx"):
        network = DistanceNetwork(shipped_model(name), threads=1)
        ways[f"{name} (onnxruntime)"] = (lambda network=network: network.predict(pl, pr), n)
    table = Table(title=f"triangulation, one thread, points 1-10 m ahead (N = {n:,})")
    table.add_column("method")
    table.add_column("points/s", justify="right")
    for name, (fn, count) in ways.items():
        fn()
        start = time.perf_counter()
        fn()
        table.add_row(name, f"{count / (time.perf_counter() - start):,.0f}")
    return table


if __name__ == "__main__":
    main()
