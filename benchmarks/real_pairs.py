"""Every real stereo pair through the reconstruct flow: its consistency and each stage's cost.

    python benchmarks/real_pairs.py [--realdata DIR] [--json PATH] [--pair NAME ...]
    python benchmarks/real_pairs.py --stereo-seconds [--realdata DIR] [--pair NAME ...]

`--realdata` is the project's shared real-data folder (default: `shared/realdata` beside the
repository): its Mars 2020 NavCam pairs (`m2020_raw_api_pair/`, and each folder of
`m2020_navcam_pairs/`), each a left and right PNG with the feed's JSON beside it. Real pairs
have no range truth, so the table measures consistency: whether ingest pairs them (each alone,
and all together in one flat drop, as a user would drop them), how much of the frame and of
the ground stereo covers, dense stereo against the triangulated SIFT matches, the camera's
height above the stereo ground plane against its model's, the monocular map against the sure
stereo, and the hazard map's verdicts. Each pair is reconstructed on its own (its own drop and
store), stage by stage as the flow runs them, each stage's `run` in a fresh process so that
its seconds and its peak memory are its own. `--stereo-seconds` times the depth stage's stereo
alone instead, on each real pair beside synthetic 1024x1024 frames in the same run.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rich import box
from rich.console import Console
from rich.table import Table

from roverpipeline.flows.reconstruct import reconstruct_stages
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import ArtifactStore, open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks import depth, ingest
from roverpipeline.tasks.readers import pair_rigs, read_map, read_terrain
from rovervision.camera import StereoRig, read_model
from rovervision.camera.triangulate import triangulate
from rovervision.depth.metrics import depth_scores
from rovervision.depth.stereo import StereoDepth
from rovervision.enhance import clahe
from rovervision.terrain import HAZARD, SAFE, UNKNOWN

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"
STAGES = {stage.name: (stage, conf) for stage, conf in reconstruct_stages()}
MONO_DEPTH = depth.DepthConfig(mono="mono")  # the shipped monocular network beside stereo
PLANE_RANGE_M = (2.0, 15.0)  # the ground the plane is fitted to: clear of the rover, not far
MONO_BAND_M = (1.0, 20.0)
SURE_STEREO = 0.02  # a sure stereo pixel's error band, as a share of its range
SYNTHETIC_FRAMES = 3  # --stereo-seconds: rendered 1024x1024 pairs of the Pragyan rig...
STEREO_ROUNDS = 3  # ...and the times each real pair is timed, a synthetic frame before it


@dataclass(frozen=True)
class RealPair:
    """One real pair: a short name, and its left and right PNG with their JSON beside them."""

    name: str
    left: Path
    right: Path

    @property
    def files(self) -> list[Path]:
        return [p.with_suffix(s) for p in (self.left, self.right) for s in (".png", ".json")]


def real_pairs(root: Path) -> list[RealPair]:
    """The Mars 2020 NavCam pairs under `root`, by sol: "sol1110/04" is sol 1110, the product
    name's tile field 04 (the two sol-1110 pairs are two tiles of one frame)."""
    several = root / "m2020_navcam_pairs"
    folders = [root / "m2020_raw_api_pair", *(several.iterdir() if several.is_dir() else [])]
    pairs = []
    for folder in (f for f in folders if f.is_dir()):
        (left,), (right,) = sorted(folder.glob("NL*.png")), sorted(folder.glob("NR*.png"))
        fields = left.stem.split("_")
        pairs.append(RealPair(f"sol{fields[1]}/{fields[5]}", left, right))
    return sorted(pairs, key=lambda p: p.name)


def _status_mib(field: str) -> float:
    """A field of this process's /proc status (VmRSS, VmHWM: kB) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise KeyError(field)


def timed_stage(name: str, conf, inputs: dict, store_uri: str) -> dict:
    """One stage's `run`, in the process calling it (a fresh one): its outputs and counts, the
    seconds of the call, and the resident memory it added at its peak (Linux: the high-water
    mark, reset just before the call, less the resident size then)."""
    stage, _ = STAGES[name]
    store = open_store(store_uri)
    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the present VmRSS
    before = _status_mib("VmRSS")
    start = time.perf_counter()
    result = stage.execute(conf, inputs, store)
    seconds = time.perf_counter() - start
    return {
        "outputs": result.outputs,
        "counts": result.counts,
        "seconds": seconds,
        "peak_mib": _status_mib("VmHWM") - before,
        "base_mib": before,
    }


def in_fresh_process(name: str, conf, inputs: dict, store_uri: str) -> dict:
    """timed_stage in a process of its own, so no stage's memory or warm caches reach another."""
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=context, max_tasks_per_child=1) as pool:
        return pool.submit(timed_stage, name, conf, inputs, store_uri).result()


def reconstruct_pair(pair: RealPair, scratch: Path) -> tuple[ArtifactStore, dict, dict, dict]:
    """The pair alone in a drop of its own through the flow's stages, then the depth stage with
    the monocular source: the store, what the flow made, the mono depth and each stage's cost."""
    drop = scratch / "drop"
    drop.mkdir(parents=True)
    for path in pair.files:
        shutil.copy(path, drop)
    store_uri = str(scratch / "store")
    made: dict = {"drop": str(drop)}
    costs = {}
    for name, (stage, conf) in STAGES.items():
        inputs = {n: made[n] for n in stage.inputs if n in made}
        done = in_fresh_process(name, conf, inputs, store_uri)
        made |= done["outputs"]
        costs[name] = {k: done[k] for k in ("seconds", "peak_mib", "base_mib")}
    inputs = {n: made[n] for n in depth.INPUTS}
    mono = in_fresh_process("depth", MONO_DEPTH, inputs, store_uri)
    costs["depth --mono mono"] = {k: mono[k] for k in ("seconds", "peak_mib", "base_mib")}
    return open_store(store_uri), made, mono["outputs"]["depth"], costs


def flat_drop_pairing(pairs: list[RealPair], scratch: Path) -> dict[str, bool]:
    """Every pair's files in one flat folder, ingested at once: pair name -> whether ingest
    paired its left with its own right (and not with another pair's, e.g. the other tile's)."""
    drop = scratch / "flat-drop"
    drop.mkdir()
    for pair in pairs:
        for path in pair.files:
            shutil.copy(path, drop)
    store = open_store(str(scratch / "flat-store"))
    made = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs
    found = {
        (r["left_product_id"], r["right_product_id"])
        for r in store.read_table(made["pairs"]).to_pylist()
    }
    return {p.name: (p.left.stem, p.right.stem) in found for p in pairs}


def depth_rows(store: ArtifactStore, ref: ArtifactRef) -> dict[str, dict]:
    """map name -> its row of a one-pair depth artifact."""
    return {row["map"]: row for table in store.iter_tables(ref) for row in table.to_pylist()}


def ground_plane_height(
    points: np.ndarray, camera: np.ndarray, tol_m: float = 0.05, tries: int = 256, seed: int = 0
) -> tuple[float, float]:
    """The camera's distance to the plane most `points` lie on, and the share of the points
    within `tol_m` of it: RANSAC on a sample finds the plane among rocks and slopes, least
    squares on its inliers (twice, the inliers chosen again) settles it."""
    rng = np.random.default_rng(seed)
    sample = points[rng.choice(len(points), min(len(points), 10_000), replace=False)]
    triples = sample[rng.integers(0, len(sample), (tries, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    keep = lengths > 1e-9
    normals, anchors = normals[keep] / lengths[keep, None], triples[keep, 0]
    offsets = sample @ normals.T - np.einsum("ij,ij->i", anchors, normals)
    best = int(np.argmax((np.abs(offsets) < tol_m).sum(axis=0)))
    normal, centroid = normals[best], anchors[best]
    for _ in range(2):
        inliers = points[np.abs((points - centroid) @ normal) < tol_m]
        centroid = inliers.mean(axis=0)
        normal = np.linalg.svd(inliers - centroid, full_matrices=False)[2][-1]
    share = float(np.mean(np.abs((points - centroid) @ normal) < tol_m))
    return float(abs((camera - centroid) @ normal)), share


def dense_against_sparse(store, made: dict, pair_id: str, rig: StereoRig, stereo) -> dict:
    """|dense - sparse| / sparse at the matched keypoints: the stereo map at each keypoint's
    nearest left pixel against the range its CAHVORE triangulation gives."""
    rows = [r for r in store.read_table(made["matches"]).to_pylist() if r["pair_id"] == pair_id]
    if not rows:
        return {"dense_sparse_n": 0}
    left = np.array([[r["x_left"], r["y_left"]] for r in rows], float).reshape(-1, 2)
    right = np.array([[r["x_right"], r["y_right"]] for r in rows], float).reshape(-1, 2)
    sparse = np.linalg.norm(
        triangulate(rig.left, rig.right, left, right)[0] - rig.left.center, axis=1
    )
    cols, lines = np.rint(left[:, 0]).astype(int), np.rint(left[:, 1]).astype(int)
    inside = (cols >= 0) & (lines >= 0) & (cols < stereo.shape[1]) & (lines < stereo.shape[0])
    dense = np.full(len(left), np.nan)
    dense[inside] = stereo[lines[inside], cols[inside]]
    both = np.isfinite(dense) & np.isfinite(sparse) & (sparse > 0)
    gap = np.abs(dense[both] - sparse[both]) / sparse[both]
    if not len(gap):
        return {"dense_sparse_n": 0}
    return {
        "dense_sparse_n": len(gap),
        "dense_sparse_median": float(np.median(gap)),
        "dense_sparse_p95": float(np.percentile(gap, 95)),
    }


def ground_figures(rig: StereoRig, stereo: np.ndarray) -> dict:
    """How much of the ground stereo covers, and the left camera's height above the plane of
    the stereo points on it (below the horizon, 2-15 m) beside the model's own, -C_z."""
    xs, ys = np.meshgrid(np.arange(stereo.shape[1], dtype=float), np.arange(stereo.shape[0]))
    origins, directions = rig.left.unproject(np.stack([xs.ravel(), ys.ravel()], axis=1))
    below = directions[:, 2] > 0  # the nav frame's z is down: rays towards the ground
    ranges = stereo.ravel().astype(float)
    figures = {
        "ground_with_stereo": float(np.isfinite(ranges[below]).mean()) if below.any() else None,
        "camera_height_model_m": float(-rig.left.center[2]),
    }
    with np.errstate(invalid="ignore"):
        ground = below & (ranges >= PLANE_RANGE_M[0]) & (ranges <= PLANE_RANGE_M[1])
    if ground.sum() >= 100:
        points = origins[ground] + ranges[ground, None] * directions[ground]
        height_m, inliers = ground_plane_height(points, rig.left.center)
        figures |= {"camera_height_plane_m": height_m, "plane_inliers": inliers}
        figures["camera_height_gap_m"] = abs(height_m - figures["camera_height_model_m"])
    return figures


def mono_against_stereo(maps: dict[str, dict]) -> dict:
    """AbsRel of the aligned monocular map against the sure stereo pixels of the same run, and
    whether the alignment held (a flagged fit leaves no monocular map to score)."""
    if "mono" not in maps:
        return {}
    stereo, error = read_map(maps["stereo"]), read_map(maps["stereo"], "error_m")
    with np.errstate(invalid="ignore"):
        sure = np.where(error <= SURE_STEREO * stereo, stereo, np.nan)
    scores = depth_scores(read_map(maps["mono"]), sure, MONO_BAND_M)
    figures = {"mono_aligned": bool(maps["mono"]["align_ok"]), "mono_n": scores["n"]}
    return figures | {"mono_abs_rel": scores["abs_rel"], "mono_fit": maps["mono"]["align_reason"]}


def hazard_shares(store: ArtifactStore, terrain: ArtifactRef) -> dict:
    """Shares of the site's DEM cells with a height that the hazard map calls safe, hazard or
    unknown (the rest of the grid holds no data, and would only dilute them)."""
    sites = read_terrain(store, terrain)
    if not sites:
        return {}
    [(dem, hazards)] = sites.values()
    verdicts = hazards.traversability[np.isfinite(dem.height)]
    codes = {"safe": SAFE, "hazard": HAZARD, "unknown": UNKNOWN}
    return {f"dem_{label}": float(np.mean(verdicts == code)) for label, code in codes.items()}


def pair_figures(store: ArtifactStore, made: dict, mono_ref: ArtifactRef) -> dict:
    """The consistency figures of a pair reconstructed on its own (empty where it did not pair)."""
    rigs = pair_rigs(store, made["pairs"])
    if len(rigs) != 1 or None in rigs.values():
        return {}
    [(pair_id, rig)] = rigs.items()
    stereo = read_map(depth_rows(store, made["depth"])["stereo"])
    figures = {"stereo_valid": float(np.isfinite(stereo).mean())}
    figures |= ground_figures(rig, stereo)
    figures |= dense_against_sparse(store, made, pair_id, rig, stereo)
    figures |= mono_against_stereo(depth_rows(store, mono_ref))
    return figures | hazard_shares(store, made["terrain"])


def stereo_inputs(pair: RealPair, scratch: Path) -> tuple[StereoRig, np.ndarray, np.ndarray]:
    """The pair's rig as ingest reads it (a drop and store of its own) and its two images, grey
    and CLAHE-enhanced."""
    drop = scratch / "drop"
    drop.mkdir(parents=True)
    for path in pair.files:
        shutil.copy(path, drop)
    store = open_store(str(scratch / "store"))
    made = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs
    [rig] = pair_rigs(store, made["pairs"]).values()
    left, right = (clahe(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for p in (pair.left, pair.right))
    return rig, left, right


def synthetic_inputs(scratch: Path) -> tuple[StereoRig, list[tuple[np.ndarray, np.ndarray]]]:
    """The Pragyan rig and SYNTHETIC_FRAMES rendered 1024x1024 pairs, CLAHE-enhanced."""
    generate(scratch, SynthOptions(sites=1, frames=SYNTHETIC_FRAMES, seed=7, size=(1024, 1024)))
    calibration = scratch / "nav" / "calibration"
    rig = StereoRig(
        *(read_model(calibration / f"ch3_nav_{s}_cahv.txt", units="mm") for s in ("left", "right"))
    )
    lefts = sorted(scratch.glob("nav/data/calibrated/*/*_ncl_*.png"))
    rights = sorted(scratch.glob("nav/data/calibrated/*/*_ncr_*.png"))  # each after its left
    frames = [
        tuple(clahe(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)) for p in pair)
        for pair in zip(lefts, rights, strict=True)
    ]
    return rig, frames


def stereo_seconds(pairs: list[RealPair], scratch: Path) -> dict:
    """Median seconds of the depth stage's stereo a pair: synthetic frames and each real pair,
    interleaved in one run (this machine's speed drifts between hours). A drop's synthetic
    pairs share one rig, whose grids the stage makes once, so they are timed on one StereoDepth
    made before; each real pair has its own models, so its StereoDepth is made in its time."""
    rig, frames = synthetic_inputs(scratch / "synthetic")
    warm = StereoDepth(rig)
    warm.range_map(*frames[0])
    reals = [stereo_inputs(p, scratch / f"stereo-{n}") for n, p in enumerate(pairs)]
    synthetic: list[float] = []
    real: dict[str, list[float]] = {p.name: [] for p in pairs}
    for round_ in range(STEREO_ROUNDS):
        for number, (pair, (real_rig, left, right)) in enumerate(zip(pairs, reals, strict=True)):
            start = time.perf_counter()
            warm.range_map(*frames[(round_ + number) % len(frames)])
            middle = time.perf_counter()
            StereoDepth(real_rig).range_map(left, right)
            synthetic.append(middle - start)
            real[pair.name].append(time.perf_counter() - middle)
    per_pair = {name: statistics.median(seconds) for name, seconds in real.items()}
    every = [s for seconds in real.values() for s in seconds]
    return {
        "synthetic_s": statistics.median(synthetic),
        "real_s": statistics.median(every),
        "ratio": statistics.median(every) / statistics.median(synthetic),
        "pairs": per_pair,
    }


def _fmt(value, spec: str) -> str:
    missing = value is None or (isinstance(value, float) and np.isnan(value))
    return "-" if missing else format(value, spec)


# columns: (heading, figure, format, what the summary shows beside the median: "min", "max")
COLUMNS = (
    ("stereo valid", "stereo_valid", ".1%", "min"),
    ("ground w/ stereo", "ground_with_stereo", ".1%", "min"),
    ("matches", "dense_sparse_n", "g", "min"),
    ("dense/sparse med", "dense_sparse_median", ".3f", "max"),
    ("dense/sparse p95", "dense_sparse_p95", ".3f", "max"),
    ("plane h m", "camera_height_plane_m", ".3f", None),
    ("-C_z m", "camera_height_model_m", ".3f", None),
    ("h gap m", "camera_height_gap_m", ".3f", "max"),
    ("mono AbsRel", "mono_abs_rel", ".3f", "max"),
    ("safe", "dem_safe", ".1%", "min"),
    ("hazard", "dem_hazard", ".1%", None),
    ("unknown", "dem_unknown", ".1%", "max"),
)


def summary(rows: list[dict]) -> dict:
    """The median over the pairs of each figure, with the worst pair's where that matters."""
    out: dict = {"pair": "summary"}
    for key in ("paired_alone", "paired_flat", "mono_aligned"):
        out[key] = f"{sum(bool(r.get(key)) for r in rows)}/{len(rows)}"
    for _, key, _, worst in COLUMNS:
        values = [r[key] for r in rows if r.get(key) is not None and not np.isnan(r[key])]
        out[key] = statistics.median(values) if values else None
        if worst and values:
            out[f"{key}_{worst}"] = min(values) if worst == "min" else max(values)
    for stage in rows[0]["stages"]:
        costs = [r["stages"][stage] for r in rows]
        out.setdefault("stages", {})[stage] = {
            "seconds": statistics.median(c["seconds"] for c in costs),
            "seconds_max": max(c["seconds"] for c in costs),
            "peak_mib": statistics.median(c["peak_mib"] for c in costs),
            "peak_mib_max": max(c["peak_mib"] for c in costs),
        }
    return out


def table(rows: list[dict], total: dict) -> Table:
    """One row a pair and the summary, one line a row (it pastes as Markdown); each stage's
    cell is its seconds / the peak MiB it added."""
    grid = Table(title=f"{len(rows)} real NavCam pairs, each reconstructed alone", box=box.MARKDOWN)
    stages = list(rows[0]["stages"])
    headings = ["pair", "paired alone/flat", *(c[0] for c in COLUMNS)]
    for heading in [*headings, *(f"{s.replace('_', '-')} s/MiB" for s in stages)]:
        grid.add_column(
            heading, justify="left" if heading in headings[:2] else "right", no_wrap=True
        )
    yes = {True: "yes", False: "NO"}
    for r in rows:
        cells = [_fmt(r.get(key), spec) for _, key, spec, _ in COLUMNS]
        if r.get("mono_aligned") is False:
            cells[[c[1] for c in COLUMNS].index("mono_abs_rel")] = "not aligned"
        costs = [
            f"{r['stages'][s]['seconds']:.1f}/{r['stages'][s]['peak_mib']:.0f}" for s in stages
        ]
        paired = f"{yes[r['paired_alone']]}/{yes[r['paired_flat']]}"
        grid.add_row(r["pair"], paired, *cells, *costs)
    cells = []
    for _, key, spec, worst in COLUMNS:
        cell = _fmt(total.get(key), spec)
        if worst and total.get(f"{key}_{worst}") is not None:
            cell += f" ({worst} {_fmt(total[f'{key}_{worst}'], spec)})"
        if key == "mono_abs_rel":
            cell += f", {total['mono_aligned']} aligned"
        cells.append(cell)
    costs = [
        f"{c['seconds']:.1f}/{c['peak_mib']:.0f}"
        f" (max {c['seconds_max']:.1f}/{c['peak_mib_max']:.0f})"
        for c in total["stages"].values()
    ]
    grid.add_row("summary", f"{total['paired_alone']} / {total['paired_flat']}", *cells, *costs)
    return grid


NOTES = (
    (
        "paired: ingest paired the pair's own left and right, alone in its drop / with every pair's"
        " files in one flat drop."
    ),
    (
        "stereo valid: share of the frame with a stereo range; ground with stereo: of the pixels"
        " whose left ray points down (z > 0 in the rover nav frame, z down), the share with one."
    ),
    (
        "dense/sparse: |stereo range - CAHVORE-triangulated SIFT match range| / the latter, at the"
        " match's nearest left pixel (matches with no stereo range skipped); median and p95."
    ),
    (
        "height plane: left camera centre to the plane (RANSAC, 5 cm inliers, then least squares)"
        f" through the stereo points below the horizon at {PLANE_RANGE_M[0]:g}-{PLANE_RANGE_M[1]:g}"
        " m; -C_z: the model's height above the nav frame's origin (the ground under the rover)."
    ),
    (
        f"mono AbsRel: mean |mono - stereo| / stereo (--mono mono, the shipped network aligned to"
        f" metric) over sure stereo pixels (error <= {SURE_STEREO:g} x range), {MONO_BAND_M[0]:g}-"
        f"{MONO_BAND_M[1]:g} m. Not aligned: the alignment flagged its fit (the JSON's"
        " mono_fit says why), so there is no monocular map."
    ),
    (
        "safe, hazard, unknown: the hazard map's verdicts, as shares of the DEM cells with a"
        " height (measured or filled); the rest of the grid has no data."
    ),
    (
        "s/MiB: each stage's run() in a fresh process: wall seconds of the call (its lazy imports"
        " and model loads included) / resident memory it added at its peak (VmHWM reset at the"
        " call, less VmRSS then; the imports before it are not counted). depth --mono mono: the"
        " depth stage again with the monocular source (the mono AbsRel's run; not a flow stage)."
    ),
    "summary: median over the pairs, with the worst pair in brackets where that matters.",
)


def print_stereo_seconds(console: Console, pairs: list[RealPair]) -> None:
    """stereo_seconds' figures: each real pair's median seconds and its ratio to a synthetic
    frame's, then all pairs together."""
    with (
        tempfile.TemporaryDirectory(prefix="rv-stereo-seconds-") as scratch,
        console.status("timing stereo"),
    ):
        timed = stereo_seconds(pairs, Path(scratch))
    console.print(f"synthetic 1024x1024 frame: {timed['synthetic_s']:.2f} s a pair")
    for name, seconds in timed["pairs"].items():
        console.print(f"{name}: {seconds:.2f} s, {seconds / timed['synthetic_s']:.2f}x")
    console.print(f"all real pairs: {timed['real_s']:.2f} s a pair, {timed['ratio']:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--realdata", type=Path, default=REALDATA, help="the shared real data")
    parser.add_argument("--json", type=Path, help="also write the rows here as JSON")
    parser.add_argument(
        "--pair", action="append", help="reconstruct only this pair (e.g. sol1280/01; repeatable)"
    )
    parser.add_argument(
        "--stereo-seconds",
        action="store_true",
        help="time the depth stage's stereo on each pair beside synthetic frames, nothing else",
    )
    args = parser.parse_args()
    console = Console()
    console.width = max(console.width, 600)  # the table whole, not wrapped, when piped
    pairs = real_pairs(args.realdata)
    if not pairs:
        parser.error(f"{args.realdata}: no Mars 2020 NavCam pairs (--realdata)")
    chosen = [p for p in pairs if not args.pair or p.name in args.pair]
    if not chosen:
        parser.error(f"no pair {args.pair} (known: {', '.join(p.name for p in pairs)})")
    if args.stereo_seconds:
        print_stereo_seconds(console, chosen)
        return
    rows = []
    with tempfile.TemporaryDirectory(prefix="rv-real-pairs-") as scratch:
        flat = flat_drop_pairing(pairs, Path(scratch))  # always every pair, tiles beside tiles
        for number, pair in enumerate(chosen):
            with console.status(f"{pair.name}: reconstructing"):
                store, made, mono_ref, costs = reconstruct_pair(pair, Path(scratch) / str(number))
                row = {"pair": pair.name, "left": pair.left.stem, "right": pair.right.stem}
                row |= {"paired_alone": made["pairs"].rows == 1, "paired_flat": flat[pair.name]}
                row |= pair_figures(store, made, mono_ref)
            rows.append({**row, "stages": costs})
    total = summary(rows)
    if args.json:
        args.json.write_text(json.dumps([*rows, total], indent=1))
    console.print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs;"
        f" data: {args.realdata}"
    )
    console.print(table(rows, total))
    for note in NOTES:
        console.print(f"  {note}")


if __name__ == "__main__":
    main()
