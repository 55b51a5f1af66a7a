"""The match stage's keypoint pairs against the truth, per band of true range: the right
keypoints refined by Lucas-Kanade (as shipped, or with other windows) and at SIFT's own
locations, each triangulated by CAHV.

    python benchmarks/match_refine.py [--seeds 2] [--seed-list S ...] [--windows 0 7]
        [--sites 2] [--frames 4] [--work DIR]

For each seed (drawn for the run unless `--seed-list` gives them) a drop is rendered and run
through the ingest, enhance, detect and match stages (each its `run` on a local store, no
Prefect); match once a window, window 0 meaning SIFT's locations (`refine_window_px=None`).
Each matched left keypoint's true range is the truth's range map interpolated in its cell,
and a keypoint on a depth edge is left out, as `rover-vision eval-distances` leaves it out.
The table gives the median of |range - true| / true in percent per band and window, over all
the seeds' keypoints, and each seed's median over all bands.
"""

from __future__ import annotations

import argparse
import platform
import secrets
import tempfile
from datetime import date
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks import detect, enhance, ingest, match
from roverpipeline.tasks.readers import pair_rigs
from rovervision.camera import triangulate
from rovervision.match import MatchConfig
from rovervision.training_set import off_edges, true_points

BANDS_M = ((1.0, 2.0), (2.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, 80.0))
SEED_RANGE = (10_000, 1_000_000)  # as unseen.py: never a seed the code, tests or cards use


def keypoint_errors(drop: Path, store_dir: Path, windows: list[int]) -> dict[int, np.ndarray]:
    """window -> (N, 2): each matched keypoint's true range and relative range error."""
    store = open_store(str(store_dir))
    made: dict = {"drop": str(drop)}
    for stage, conf in (
        (ingest, ingest.IngestConfig()),
        (enhance, enhance.EnhanceConfig()),
        (detect, detect.DetectConfig()),
    ):
        made |= stage.stage.execute(conf, made, store).outputs
    rigs = pair_rigs(store, made["pairs"])
    found = {}
    for window in windows:
        conf = match.MatchStageConfig(match=MatchConfig(refine_window_px=window or None))
        ref = match.stage.execute(conf, made, store).outputs["matches"]
        columns = ["pair_id", "x_left", "y_left", "x_right", "y_right"]
        by_pair: dict[str, list[tuple[float, ...]]] = {}
        for r in store.read_table(ref, columns=columns).to_pylist():
            by_pair.setdefault(r["pair_id"], []).append(tuple(r[c] for c in columns[1:]))
        rows = []
        for pair_id, points in sorted(by_pair.items()):
            rig, pixels = rigs[pair_id], np.array(points, float)
            with np.load(drop / "truth" / "frames" / f"{pair_id.split('.v')[0]}.npz") as truth:
                true_xyz, jump = true_points(pixels[:, :2], truth["range"], rig)
            true_xyz = off_edges(true_xyz, jump, rig.left.center)
            true_range = np.linalg.norm(true_xyz - rig.left.center, axis=1)
            xyz = triangulate(rig.left, rig.right, pixels[:, :2], pixels[:, 2:])[0]
            measured = np.linalg.norm(xyz - rig.left.center, axis=1)
            rows.append(np.stack([true_range, np.abs(measured - true_range) / true_range], 1))
        errors = np.concatenate(rows)
        found[window] = errors[np.isfinite(errors).all(axis=1)]
    return found


def _name(window: int) -> str:
    return "SIFT's locations" if window == 0 else f"refined, {window} px"


def table(per_seed: dict[int, dict[int, np.ndarray]], windows: list[int]) -> Table:
    """Per band, the keypoints (the same for every window: refining moves right keypoints only)
    and each window's median error; then each seed's median over every band."""
    out = Table(title="matched keypoints: median |range - true| / true, %")
    out.add_column("true range m")
    out.add_column("keypoints", justify="right")
    for window in windows:
        out.add_column(_name(window), justify="right")
    pooled = {w: np.concatenate([seed[w] for seed in per_seed.values()]) for w in windows}
    for low, high in BANDS_M:
        bands = [e[(e[:, 0] >= low) & (e[:, 0] < high), 1] for e in pooled.values()]
        cells = [f"{100 * np.median(b):.3f}" if len(b) else "-" for b in bands]
        out.add_row(f"{low:g}-{high:g}", str(len(bands[0])), *cells)
    for seed, found in per_seed.items():
        medians = [f"{100 * np.median(found[w][:, 1]):.3f}" for w in windows]
        out.add_row(f"seed {seed}, all", str(len(found[windows[0]])), *medians)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=2, help="seeds to draw for this run")
    parser.add_argument("--seed-list", type=int, nargs="*", help="these seeds, not drawn ones")
    parser.add_argument("--windows", type=int, nargs="+", default=[0, 7], help="0: SIFT's")
    parser.add_argument("--sites", type=int, default=2)
    parser.add_argument("--frames", type=int, default=4)
    parser.add_argument("--work", type=Path, default=None, help="kept drops and stores")
    args = parser.parse_args()
    seeds = args.seed_list or [
        SEED_RANGE[0] + secrets.randbelow(SEED_RANGE[1] - SEED_RANGE[0]) for _ in range(args.seeds)
    ]
    print(f"seeds: {' '.join(map(str, seeds))}")
    with tempfile.TemporaryDirectory(prefix="rv-match-refine-") as scratch:
        work = args.work or Path(scratch)
        per_seed = {}
        for seed in seeds:
            drop = work / f"seed{seed}-{args.sites}x{args.frames}"
            if not (drop / "truth" / "options.json").is_file():
                generate(drop, SynthOptions(sites=args.sites, frames=args.frames, seed=seed))
            per_seed[seed] = keypoint_errors(drop, work / f"{drop.name}.store", args.windows)
        Console(width=140).print(table(per_seed, args.windows))
    print(f"{platform.machine()}, {date.today()}, {args.sites} sites x {args.frames} pairs a seed")


if __name__ == "__main__":
    main()
