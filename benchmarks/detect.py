"""Detector latency on this machine: the ONNX network alone per 480x480 image, and the whole
detect call (letterbox, network, decoding, NMS) per 1024x1024 image and per stereo pair
(both images in one batch), on 1 and 2 onnxruntime threads.

    python benchmarks/detect.py [--model models/detector-yolo11n-480.onnx] [--runs 30]

The frames are a synthetic pair (CLAHE-enhanced, as the detect stage sees them).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from roverpipeline.synth.generate import SynthOptions, generate
from rovervision.detect import Detector, DetectorConfig
from rovervision.enhance import clahe
from rovervision.shipped import DETECTOR, shipped_model


def timings(fn, runs: int, warmup: int = 5) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        out.append((time.perf_counter() - start) * 1e3)
    return out


def frames() -> list[np.ndarray]:
    with tempfile.TemporaryDirectory() as root:
        generate(Path(root), SynthOptions(sites=1, frames=1, seed=3))
        paths = sorted((Path(root) / "nav" / "data" / "calibrated").rglob("*.png"))
        return [clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)) for p in paths]


def row(detector: Detector, pair: list[np.ndarray], runs: int) -> list[str]:
    """Median (p90) of the network alone, one image through detect, and a pair in one batch."""
    batch, _ = detector.preprocess(pair[:1])
    feeds = {detector.session.get_inputs()[0].name: batch}
    cells = []
    for fn in (
        lambda: detector.session.run(None, feeds),
        lambda: detector.detect(pair[:1]),
        lambda: detector.detect(pair),
    ):
        ms = timings(fn, runs)
        cells.append(f"{statistics.median(ms):.1f} ({np.percentile(ms, 90):.1f})")
    return cells


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--runs", type=int, default=30)
    args = parser.parse_args()
    model = args.model or shipped_model(DETECTOR)
    pair = frames()
    table = Table(title=f"{model.name}: median (p90) ms, {args.runs} runs after 5 warm-up")
    for column in ("threads", "network, 1 image", "detect, 1 image", "detect, pair (batch 2)"):
        table.add_column(column, justify="right")
    for threads in (1, 2):
        detector = Detector(model, DetectorConfig(threads=threads))
        table.add_row(str(threads), *row(detector, pair, args.runs))
    Console().print(table)
    print(
        f"input {detector.input_size}x{detector.input_size}, frames {pair[0].shape[1]}x{pair[0].shape[0]}"
    )


if __name__ == "__main__":
    main()
