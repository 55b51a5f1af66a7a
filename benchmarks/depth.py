"""Dense depth on one thread: seconds per 1024x1024 frame and accuracy of each depth source.

Stereo three ways, Depth Anything V2, the alignment and the fusion, timed in one run and scored
against the renderer's truth on the same frames: what each second of depth buys.

    python benchmarks/depth.py [--drop D] [--frames 4] [--runs 3] [--mono-weights DIR]

`--drop` is a synthetic drop with its truth; else one site of `--frames` pairs is rendered
(`--seed` 7). Depth Anything V2 is timed both ways it can run, on the same network input: by
transformers and torch from the weights folder, and exported (training/export_depth_anything.py,
at the frames' size) through onnxruntime, as the depth stage runs it; the alignment and fusion
take the onnxruntime maps. Without `--mono-weights` a randomly initialised model of Depth
Anything V2 Small's shape is timed, speed only. Each row is warmed on one frame, then timed
`--runs` times a frame.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy loads its BLAS
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from roverpipeline.synth.generate import SynthOptions, generate
from rovervision.camera import StereoRig, read_model
from rovervision.depth.align import align, anchors_from_ranges
from rovervision.depth.fuse import fuse
from rovervision.depth.maps import DEPTH_ANYTHING
from rovervision.depth.metrics import BANDS_M, MAIN_BAND_M, depth_scores
from rovervision.depth.stereo import StereoConfig, StereoDepth
from rovervision.enhance import clahe


def load(root: Path) -> tuple[StereoRig, list]:
    """The rig, and each pair (CLAHE-enhanced left, right) with the left's true ranges."""
    cal = root / "nav" / "calibration"
    rig = StereoRig(
        *(read_model(cal / f"ch3_nav_{s}_cahv.txt", units="mm") for s in ("left", "right"))
    )
    lefts = sorted(root.glob("nav/data/calibrated/*/*_ncl_*.png"))
    rights = sorted(root.glob("nav/data/calibrated/*/*_ncr_*.png"))  # each after its left
    frames = []
    for left, right in zip(lefts, rights, strict=True):
        pair = [clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), 2.0, (8, 8)) for p in (left, right)]
        with np.load(root / "truth" / "frames" / f"{left.stem}.npz") as truth:
            frames.append((*pair, truth["range"]))
    return rig, frames


def small_model(folder: Path) -> Path:
    """A randomly initialised model of Depth Anything V2 Small's shape, saved to `folder`."""
    import transformers

    transformers.utils.logging.disable_progress_bar()
    backbone = {"hidden_size": 384, "num_hidden_layers": 12, "num_attention_heads": 6}
    backbone |= {"patch_size": 14, "image_size": 518, "out_indices": [3, 6, 9, 12]}
    head = {"neck_hidden_sizes": [48, 96, 192, 384], "reassemble_factors": [4, 2, 1, 0.5]}
    head |= {"reassemble_hidden_size": 384, "fusion_hidden_size": 64, "head_hidden_size": 32}
    dinov2 = transformers.Dinov2Config(**backbone, reshape_hidden_states=False)
    config = transformers.DepthAnythingConfig(backbone_config=dinov2, **head)
    transformers.DepthAnythingForDepthEstimation(config).save_pretrained(folder)
    return folder


def timed(fn, items: list, runs: int) -> tuple[float, float, list]:
    """Seconds of the warm-up call on items[0], the median over `runs` passes, and the outputs."""
    start = time.perf_counter()
    fn(items[0])
    first, seconds = time.perf_counter() - start, []
    for _ in range(runs):
        outs = []
        for item in items:
            start = time.perf_counter()
            outs.append(fn(item))
            seconds.append(time.perf_counter() - start)
    return first, statistics.median(seconds), outs


def row(name: str, seconds: float, maps: list | None, truths: list) -> list[str]:
    """AbsRel and completeness 1-10 m, then AbsRel per band, pooled over the frames' pixels."""
    if maps is None:
        return [name, f"{seconds:.3f}"] + ["-"] * (2 + len(BANDS_M))
    found, truth = np.concatenate([m.ravel() for m in maps]), np.concatenate(truths, axis=None)
    main = depth_scores(found, truth, MAIN_BAND_M)
    bands = [f"{depth_scores(found, truth, band)['abs_rel']:.4f}" for band in BANDS_M]
    return [name, f"{seconds:.3f}", f"{main['abs_rel']:.4f}", f"{main['completeness']:.1%}", *bands]


def metric_maps(rig: StereoRig, model, mono: list, real: bool) -> list | None:
    """A real metric model's maps as range along each pixel's ray (it gives z-depth along the
    axis); None for a relative or a random model, which no truth scores."""
    if not (real and model.metric):
        return None
    cos = (StereoDepth(rig).rays[1] @ rig.left.unit_axis).reshape(mono[0].shape)
    return [m / cos for m in mono]


def mono_rows(args, temp: Path, rig: StereoRig, frames, stereo, matched, truths, notes) -> list:
    """Depth Anything's predict by torch and by onnxruntime, the alignment of the onnxruntime
    maps to the sure stereo pixels, and the fusion."""
    weights, real, label = args.mono_weights, args.mono_weights is not None, "Depth Anything V2"
    try:
        import torch

        from roverpipeline.training.export_depth_anything import export, load_model, torch_predict

        torch.set_num_threads(1)
        if not real:
            weights, label = small_model(temp / "da-small"), "DA-V2 random (speed only)"
        height, width = frames[0][0].shape[:2]
        made = export(weights, temp / "da.onnx", frame_size=(width, height))
        from rovervision.depth.depth_anything import DepthAnything

        model, network = DepthAnything(made.out, threads=1), load_model(weights)
    except ImportError as err:
        notes.append(f"Depth Anything skipped: transformers, torch and onnx are needed ({err})")
        return []
    shape = "x".join(str(side) for side in model.input_shape[::-1])
    parity = f"max |onnxruntime - torch| {made.max_diff:.2g} (allowed {made.allowed:.2g})"
    notes.append(f"Depth Anything V2: network input {shape}, {parity}")

    def by_torch(image: np.ndarray) -> np.ndarray:
        out = torch_predict(network, model.preprocess(image))
        return cv2.resize(out, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_LINEAR)

    rows = []
    for name, predict in (("torch", by_torch), ("onnxruntime", model.predict)):
        _, seconds, mono = timed(lambda f, p=predict: p(f[0]), frames, args.runs)
        rows.append(row(f"{label}, {name}", seconds, metric_maps(rig, model, mono, real), truths))
    # mono: onnxruntime's maps, timed last, as the depth stage makes them
    relative = [1.0 / m if model.metric else m for m in mono]  # align fits inverse depth

    def aligned(job):
        rel, sm, (left, _, _) = job
        with np.errstate(invalid="ignore"):
            sure = sm.valid & (sm.error_m <= 0.02 * sm.range_m)
        anchors = anchors_from_ranges(rig.left, sm.range_m, sure)
        return align(rel, rig.left, anchors, DEPTH_ANYTHING, left)

    # aligned and corrected on the stereo before its specks are dropped, as the stage does
    _, seconds, fits = timed(aligned, list(zip(relative, matched, frames, strict=True)), args.runs)
    maps = [m for m, _ in fits]
    name = f"alignment ({sum(fit.ok for _, fit in fits)}/{len(fits)} fits ok)"
    rows.append(row(name, seconds, [m.range_m for m in maps] if real else None, truths))
    jobs = list(zip(stereo, maps, matched, strict=True))
    _, seconds, fused = timed(lambda j: fuse(j[0], j[1], anchors=j[2]), jobs, args.runs)
    rows.append(row("fusion", seconds, [m.range_m for m in fused] if real else None, truths))
    if not real:
        notes.append("random weights: flagged fits make no aligned map, so those times are low")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drop", type=Path, default=None, help="a synthetic drop with truth")
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument(
        "--mono-weights", type=Path, default=None, help="a local DA-V2 weights folder"
    )
    args = parser.parse_args()
    cv2.setNumThreads(1)
    rows, notes, stereo = [], [], None
    with tempfile.TemporaryDirectory() as temp:
        drop = args.drop or Path(temp) / "drop"
        if args.drop is None:
            generate(drop, SynthOptions(sites=1, frames=args.frames, seed=args.seed))
        rig, frames = load(drop)
        truths = [truth for _, _, truth in frames]
        for name, conf in (
            ("stereo", StereoConfig()),
            ("stereo, whole range only", StereoConfig(fine_min_range_m=None)),
            ("stereo, full size", StereoConfig(scale=1.0)),
        ):
            depth = StereoDepth(rig, conf)
            first, seconds, maps = timed(lambda f, d=depth: d.range_map(*f[:2]), frames, args.runs)
            if stereo is None:  # the default's maps, and its matched ones for the anchors
                stereo = maps
                matched = [depth.matched_map(left, right) for left, right, _ in frames]
            rows.append(row(name, seconds, [m.range_m for m in maps], truths))
            notes.append(f"{name}: first frame {first:.2f} s, ~{first - seconds:.2f} s of it setup")
        rows += mono_rows(args, Path(temp), rig, frames, stereo, matched, truths, notes)
    table = Table(title=f"one thread, {len(frames)} frames, median s/frame ({args.runs} runs)")
    table.add_column("source", no_wrap=True)
    bands = [f"AbsRel\n{low:g}-{high:g} m" for low, high in BANDS_M]
    for column in ["median\ns/frame", "AbsRel\n1-10 m", "complete\n1-10 m", *bands]:
        table.add_column(column, justify="right")
    for cells in rows:
        table.add_row(*cells)
    console = Console()
    console.width = max(console.width, 120)  # the table whole, not wrapped, when piped
    console.print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    rendered = f"rendered into a temp folder, 1 site x {args.frames} pairs, seed {args.seed}"
    console.print(f"drop: {args.drop or rendered}")
    console.print(table)
    for note in notes:
        console.print(f"  {note}")


if __name__ == "__main__":
    main()
