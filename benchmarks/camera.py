"""Camera model throughput on one thread: project, unproject and triangulate, points per second.

Compares the vectorized models with a straightforward per-point Python loop and with
OpenCV's triangulatePoints on the CAHV 3x4 matrices, on the real ISRO NavCam rig (CAHV)
and on CAHVOR/CAHVORE variants of it.

    python benchmarks/camera.py [--n 1000000] [--repeats 3]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy loads its BLAS
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from rovervision.camera import CAHVOR, CAHVORE, read_model, triangulate

RIG = Path(__file__).resolve().parents[1] / "tests" / "data" / "realdata"


def best_time(repeats: int, fn, *args) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - start)
    return min(times)


def loop_triangulate(left, right, px_left, px_right) -> np.ndarray:
    """The per-point Python version a user would write first."""
    out = np.empty((len(px_left), 3))
    for i in range(len(px_left)):
        rays = []
        for model, (x, y) in ((left, px_left[i]), (right, px_right[i])):
            d = np.cross(model.v - y * model.a, model.h - x * model.a)
            d = d / np.linalg.norm(d)
            rays.append(d if d @ model.a > 0 else -d)
        u1, u2 = rays
        w = left.c - right.c
        b, dd, e = u1 @ u2, u1 @ w, u2 @ w
        s, t = (b * e - dd) / (1 - b * b), (e - b * dd) / (1 - b * b)
        out[i] = 0.5 * (left.c + s * u1 + right.c + t * u2)
    return out


def distorted(model, kind: str):
    o = model.unit_axis + np.array([0.003, -0.002, 0.001])
    common = {"c": model.c, "a": model.a, "h": model.h, "v": model.v, "o": o / np.linalg.norm(o)}
    common["image_size"] = model.image_size
    if kind == "CAHVOR":
        return CAHVOR(**common, r=(0.0, -0.1, 0.02))
    return CAHVORE(**common, r=(0.0, -0.05, 0.01), e=(1e-3, 2e-3, 0.0), model_type=3, linearity=0.4)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--loop-n", type=int, default=20_000, help="points for the per-point loop")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cv2.setNumThreads(1)

    left = read_model(RIG / "ch3_nav_left_cahv.txt", units="mm")
    right = read_model(RIG / "ch3_nav_right_cahv.txt", units="mm")
    rng = np.random.default_rng(0)
    n = args.n
    # points the left camera sees, 1 to 20 m out, as matched keypoints would be
    origins, directions = left.unproject(rng.uniform(0, 1023, (n, 2)))
    points = origins + rng.uniform(1.0, 20.0, (n, 1)) * directions

    table = Table(title=f"Camera models, one thread, N = {n:,} (ISRO NavCam rig)")
    for column in ("model", "operation", "implementation", "seconds", "points/s"):
        table.add_column(column, justify="right" if column in ("seconds", "points/s") else "left")

    def row(model_name, op, impl, seconds, count):
        table.add_row(model_name, op, impl, f"{seconds:.4f}", f"{count / seconds / 1e6:.2f} M")

    for name, lm, rm in (
        ("CAHV", left, right),
        ("CAHVOR", distorted(left, "CAHVOR"), distorted(right, "CAHVOR")),
        ("CAHVORE", distorted(left, "CAHVORE"), distorted(right, "CAHVORE")),
    ):
        pl, pr = lm.project(points), rm.project(points)
        row(name, "project", "rover-vision", best_time(args.repeats, lm.project, points), n)
        row(name, "unproject", "rover-vision", best_time(args.repeats, lm.unproject, pl), n)
        row(
            name,
            "triangulate",
            "rover-vision",
            best_time(args.repeats, triangulate, lm, rm, pl, pr),
            n,
        )

    pl, pr = left.project(points), right.project(points)
    pml, pmr = left.projection_matrix(), right.projection_matrix()
    xl, xr = np.ascontiguousarray(pl.T), np.ascontiguousarray(pr.T)
    seconds = best_time(args.repeats, cv2.triangulatePoints, pml, pmr, xl, xr)
    row("CAHV", "triangulate", "cv2.triangulatePoints (3x4)", seconds, n)
    m = min(args.loop_n, n)
    seconds = best_time(1, loop_triangulate, left, right, pl[:m], pr[:m])
    row("CAHV", "triangulate", "per-point Python loop", seconds, m)

    xyz, _ = triangulate(left, right, pl, pr)
    homogeneous = cv2.triangulatePoints(pml, pmr, xl, xr)
    opencv_xyz = (homogeneous[:3] / homogeneous[3]).T
    console = Console()
    console.print(table)
    console.print(
        f"max |rover-vision - truth| = {np.abs(xyz - points).max():.2e} m; "
        f"max |OpenCV - truth| = {np.abs(opencv_xyz - points).max():.2e} m; "
        f"max |loop - truth| = {np.abs(loop_triangulate(left, right, pl[:1000], pr[:1000]) - points[:1000]).max():.2e} m"
    )


if __name__ == "__main__":
    main()
