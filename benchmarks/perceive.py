"""The onboard chain on one thread: median milliseconds per stage and per 1024x1024 pair
(CLAHE, detect, match, triangulate), beside the naive chain a user would write first
(SIFT on both whole frames, matches kept inside the boxes, a per-point triangulation loop),
in the same run on the same pairs; then triangulation throughput in points per second:
CAHV vectorized, the distance networks through onnxruntime, the per-point loop, OpenCV.

    python benchmarks/perceive.py [--pairs 4] [--runs 5] [--seed 5] [--detector M ...]

The pairs are a synthetic drop's (ISRO rig; `--seed` draws another site); our chain runs
with each shipped detector build (the int8 flight build and the float model, and each
`--detector` given), each warm, pair after pair as onboard; the naive chain runs once a pair,
with the float model.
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

from rovervision.camera import StereoRig, read_model, triangulate
from rovervision.detect import Detector, DetectorConfig
from rovervision.distance_net import DistanceNetwork
from rovervision.enhance import clahe
from rovervision.match import MatchConfig, geometric_inliers
from rovervision.perceive import perceive_pair
from rovervision.shipped import DETECTOR, DETECTOR_FLIGHT, shipped_model
from synth.generate import SynthOptions, generate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from camera import loop_triangulate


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
        "rover-vision, int8 detector": Detector(
            shipped_model(DETECTOR_FLIGHT), DetectorConfig(threads=1)
        ),
        "rover-vision, float detector": Detector(
            shipped_model(DETECTOR), DetectorConfig(threads=1)
        ),
    }
    for path in args.detector:
        chains[f"rover-vision, {path.name}"] = Detector(path, DetectorConfig(threads=1))
    timings: dict[str, dict[str, list[float]]] = {}
    objects: dict[str, int] = {}
    for name, detector in chains.items():  # each chain warm, pair after pair, as onboard
        perceive_pair(*pairs[0], rig, detector)
        for _ in range(args.runs):
            for left, right in pairs:
                result = perceive_pair(left, right, rig, detector)
                objects[name] = objects.get(name, 0) + len(result.objects)
                for stage, ms in result.milliseconds.items():
                    timings.setdefault(name, {}).setdefault(stage, []).append(ms)
    float_detector = chains["rover-vision, float detector"]
    for left, right in pairs:  # the naive chain once a pair: it takes seconds
        for step, ms in naive_pair(left, right, rig, float_detector).items():
            timings.setdefault("naive, float detector", {}).setdefault(step, []).append(ms)
    title = (
        f"one thread, {len(pairs)} pairs (seed {args.seed}), median ms ({args.runs} runs of ours)"
    )
    table = Table(title=title)
    table.add_column("chain")
    table.add_column("step")
    table.add_column("median ms", justify="right")
    for name, steps in timings.items():
        for step, values in steps.items():
            table.add_row(name, step, f"{statistics.median(values):.1f}")
        if name in objects:
            per_pair = objects[name] / args.runs / len(pairs)
            table.add_row(name, "objects a pair", f"{per_pair:.1f}")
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
