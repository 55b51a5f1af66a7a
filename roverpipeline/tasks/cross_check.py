"""Stage cross-check: independent measurements of the same things, compared, never hidden.

Per pair: pycolmap's triangulation of the matched keypoints with the known cameras against
the CAHV triangulation; the stage-5 object distances against the fused range map at their
keypoints; stereo against monocular range where a pair has both. Per site: the placement's
own checks, and the SfM points against the fused cloud. One `checks` table, every row with
its value, tolerance and verdict; the reconstruct summary and report show the failures.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa

from roverpipeline.schemas import CHECKS, ArtifactRef, artifact_key
from roverpipeline.storage import ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.readers import pair_rigs, read_map, read_poses, read_site_clouds
from rovervision.camera.triangulate import triangulate
from rovervision.depth.stereo import NEARLY_EMPTY_SHARE
from rovervision.place.colmap import ColmapCamera, known_cameras, triangulate_known

STAGE = "cross_check"
STAGE_VERSION = 4  # 2: stereo coverage; 3: mono within its own band, px gaps; 4: empty clouds
INPUTS = (
    "pairs",
    "matches",
    "objects",
    "depth",
    "poses",
    "site_points",
    "place_checks",
    "site_models",
)
MONO_MAPS = ("mono", "depth-anything")


@dataclass(frozen=True)
class CrossCheckConfig:
    """The tolerances each check passes within (all in the key)."""

    # pycolmap's linear triangulation against CAHV least squares, as the disparity (px) the
    # two points' ranges differ by: a share of range would fail a far point for a gap a near
    # one passes, and a real NavCam tile's CAHVORE models, which pycolmap's cameras only
    # approximate, part the two by a few hundredths of a pixel
    triangulation_median_px: float = 0.05
    triangulation_p95_px: float = 0.5
    object_range_relative: float = 0.02  # objects' stage-5 range against the fused map
    stereo_mono_relative: float = 0.05  # median |mono - stereo| / stereo
    sfm_cloud_median_m: float = 0.02  # SfM points to the nearest fused point
    # share of the frame stereo leaves unmeasured: above this the map is as good as empty (a
    # wrong rig or a right image of another frame), whatever placement and fusion then say
    stereo_unmeasured: float = 1.0 - NEARLY_EMPTY_SHARE


def key(conf: CrossCheckConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The checks' key: the tolerances and the inputs."""
    return artifact_key("checks", STAGE_VERSION, asdict(conf), [inputs[n].key for n in INPUTS])


def check_row(site, pair_id, check, value, tolerance, unit, detail=None) -> dict:
    """One check; it passes when its value is measured and within the tolerance."""
    measured = value is not None and bool(np.isfinite(value))
    return {
        "site_id": site,
        "pair_id": pair_id,
        "check": check,
        "value": float(value) if measured else None,
        "tolerance": float(tolerance),
        "unit": unit,
        "passed": measured and float(value) <= tolerance,
        "detail": detail,
    }


def _keypoints(store: ArtifactStore, matches: ArtifactRef) -> dict[str, dict[int, np.ndarray]]:
    """pair_id -> object -> its keypoint pairs (N, 4): x_left, y_left, x_right, y_right."""
    grouped: dict[str, dict[int, list]] = {}
    columns = ["pair_id", "object", "x_left", "y_left", "x_right", "y_right"]
    for r in store.read_table(matches, columns=columns).to_pylist():
        grouped.setdefault(r["pair_id"], {}).setdefault(r["object"], []).append(
            (r["x_left"], r["y_left"], r["x_right"], r["y_right"])
        )
    return {
        pid: {obj: np.array(rows, float) for obj, rows in objs.items()}
        for pid, objs in grouped.items()
    }


def triangulation_checks(conf, site, pair_id, rig, keypoints, cameras=None) -> list[dict]:
    """pycolmap against CAHV on the pair's matched keypoints: the distance between the two
    points as disparity, f B |gap| / range^2 (px); `cameras`, the rig's `known_cameras`
    where the caller has them."""
    if not keypoints:
        return []
    points = np.concatenate(list(keypoints.values()))
    ours, _ = triangulate(rig.left, rig.right, points[:, :2], points[:, 2:])
    theirs = triangulate_known(rig, points[:, :2], points[:, 2:], cameras)
    focal_baseline = rig.left.hs * np.linalg.norm(rig.right.center - rig.left.center)
    ranges = np.linalg.norm(ours - rig.left.center, axis=1)
    gap = focal_baseline * np.linalg.norm(ours - theirs, axis=1) / ranges**2
    gap = gap[np.isfinite(gap)]
    detail = f"{len(gap)} keypoints"
    median = float(np.median(gap)) if len(gap) else None
    p95 = float(np.percentile(gap, 95)) if len(gap) else None
    return [
        check_row(
            site,
            pair_id,
            "colmap_vs_cahv_median",
            median,
            conf.triangulation_median_px,
            "px",
            detail,
        ),
        check_row(
            site, pair_id, "colmap_vs_cahv_p95", p95, conf.triangulation_p95_px, "px", detail
        ),
    ]


def _cameras_of(rig, made: dict) -> tuple[ColmapCamera, ColmapCamera]:
    """The rig's `known_cameras`, made once a rig in `made` (rig_id -> cameras): pairs of
    one rig would linearize the same models again."""
    if rig.rig_id not in made:
        made[rig.rig_id] = known_cameras(rig)
    return made[rig.rig_id]


def _map_at(range_m: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """The map's values at the nearest pixels (NaN outside)."""
    cols, rows = np.rint(pixels[:, 0]).astype(int), np.rint(pixels[:, 1]).astype(int)
    inside = (cols >= 0) & (rows >= 0) & (cols < range_m.shape[1]) & (rows < range_m.shape[0])
    values = np.full(len(pixels), np.nan)
    values[inside] = range_m[rows[inside], cols[inside]]
    return values


def object_checks(conf, site, pair_id, objects, keypoints, fused) -> list[dict]:
    """Each object's stage-5 range against the fused map's median at its keypoints."""
    gaps = []
    for obj in objects:
        points = keypoints.get(obj["object"])
        if points is None or obj["range_m"] is None or fused is None:
            continue
        at = _map_at(fused, points[:, :2])
        at = at[np.isfinite(at)]
        if len(at):
            gaps.append(abs(np.median(at) - obj["range_m"]) / obj["range_m"])
    if not objects:
        return []
    value = float(np.median(gaps)) if gaps else None
    detail = f"{len(gaps)} of {len(objects)} objects have fused ranges at their keypoints"
    return [
        check_row(
            site, pair_id, "objects_vs_depth", value, conf.object_range_relative, "ratio", detail
        )
    ]


def stereo_coverage_check(conf, site, pair_id, stereo) -> list[dict]:
    """The share of the frame without a stereo range: a map nearly empty fails."""
    if stereo is None:
        return [
            check_row(site, pair_id, "stereo_unmeasured", None, conf.stereo_unmeasured, "ratio")
        ]
    missing = float(np.mean(~np.isfinite(stereo)))
    detail = f"{np.isfinite(stereo).mean():.1%} of the frame has a stereo range"
    return [
        check_row(
            site, pair_id, "stereo_unmeasured", missing, conf.stereo_unmeasured, "ratio", detail
        )
    ]


def stereo_mono_check(
    conf, site, pair_id, stereo, mono, mono_band: float | None = None
) -> list[dict]:
    """Median relative difference of the aligned monocular map from stereo where both hold,
    within the tolerance or the map's own band (`mono_band`: its error as a share of its
    range) where that is wider: an alignment keeps a real frame's map that is 7 % off and
    says so; a map off by more than it says fails."""
    if stereo is None or mono is None:
        return []
    both = np.isfinite(stereo) & np.isfinite(mono)
    if not both.any():
        return [
            check_row(site, pair_id, "stereo_vs_mono", None, conf.stereo_mono_relative, "ratio")
        ]
    gap = np.abs(mono[both] - stereo[both]) / stereo[both]
    tolerance, detail = conf.stereo_mono_relative, f"{int(both.sum())} pixels"
    if mono_band is not None and mono_band > tolerance:
        tolerance, detail = float(mono_band), f"{detail}, within the map's band"
    return [
        check_row(
            site, pair_id, "stereo_vs_mono", float(np.median(gap)), tolerance, "ratio", detail
        )
    ]


def sfm_cloud_check(conf, site, points: np.ndarray, cloud) -> list[dict]:
    """Median distance from the SfM points to the nearest fused point."""
    if len(points) == 0 or cloud is None or len(cloud) == 0:
        return []
    from scipy.spatial import cKDTree  # the site extra; only reconstruction needs it

    distance, _ = cKDTree(cloud.xyz).query(points, distance_upper_bound=1.0)
    near = distance[np.isfinite(distance)]
    detail = f"{len(near)} of {len(points)} SfM points within 1 m of the cloud"
    value = float(np.median(near)) if len(near) else None
    return [check_row(site, None, "sfm_vs_cloud", value, conf.sfm_cloud_median_m, "m", detail)]


def cloud_check(site, points: int, frames: int) -> list[dict]:
    """A placed site whose fused cloud holds no point: fusion found none of its frames' ranges
    sure enough (fuse's max_error_m within its max_range_m), so it has no DEM, no hazard
    map and no files, however well it was placed."""
    frames_text = f"{frames} placed frame{'s' * (frames != 1)}"
    detail = (
        f"{points} points fused from {frames_text}"
        if points
        else f"no range of its {frames_text} is sure enough to be a point of the cloud"
    )
    return [check_row(site, None, "cloud_empty", float(points == 0), 0.0, "flag", detail)]


def _cloud_points(store: ArtifactStore, models: ArtifactRef) -> dict[str, int]:
    """site_id -> its fused cloud's points (sites fusion gave no cloud are absent)."""
    table = store.read_table(models, columns=["site_id", "kind", "count"]).to_pylist()
    return {r["site_id"]: r["count"] for r in table if r["kind"] == "cloud"}


def _depth_layers(
    store: ArtifactStore, depth: ArtifactRef, pair_ids: set[str]
) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, float]]:
    """pair_id -> {map name: range (H, W)} of the pairs asked, and pair_id -> its monocular
    map's band as a share of its range (the alignment's one figure, so its median); the
    other bands and the sources, which no check reads, are left in the files."""
    layers: dict[str, dict[str, np.ndarray]] = {}
    mono_bands: dict[str, float] = {}
    columns = ["pair_id", "map", "width", "height", "range_m", "error_m"]
    for table in store.iter_tables(depth, columns=columns):
        for row in table.to_pylist():
            if row["pair_id"] in pair_ids:
                ranges = read_map(row)
                layers.setdefault(row["pair_id"], {})[row["map"]] = ranges
                valid = np.isfinite(ranges)
                if row["map"] in MONO_MAPS and valid.any():
                    share = read_map(row, "error_m")[valid] / ranges[valid]
                    mono_bands[row["pair_id"]] = float(np.median(share))
    return layers, mono_bands


def _result(checks: ArtifactRef, store: ArtifactStore, *, reused: bool) -> StageResult:
    passed = store.read_table(checks, columns=["passed"]).column("passed").to_pylist()
    counts = {"checks_passed": sum(passed), "checks_failed": len(passed) - sum(passed)}
    return StageResult({"checks": checks}, counts, reused)


def run(
    conf: CrossCheckConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """Every check of every placed site; returns at once if checked before."""
    refs = [inputs[n] for n in INPUTS]
    if store.exists("checks", output_key):
        return _result(store.ref("checks", output_key), store, reused=True)
    poses = read_poses(store, inputs["poses"])
    rigs = pair_rigs(store, inputs["pairs"])
    keypoints = _keypoints(store, inputs["matches"])
    objects: dict[str, list[dict]] = {}
    for row in store.read_table(
        inputs["objects"], columns=["pair_id", "object", "range_m"]
    ).to_pylist():
        objects.setdefault(row["pair_id"], []).append(row)
    sparse: dict[str, list] = {}
    for r in store.read_table(inputs["site_points"]).to_pylist():
        sparse.setdefault(r["site_id"], []).append((r["x"], r["y"], r["z"]))
    # only SfM's points are checked against the clouds: odometry's sites need none read
    clouds = read_site_clouds(store, inputs["site_models"]) if sparse else {}
    cloud_points = _cloud_points(store, inputs["site_models"])
    rows = store.read_table(inputs["place_checks"]).to_pylist()
    sites: dict[str, list[str]] = {}
    for pair_id, row in poses.items():
        sites.setdefault(row["site_id"], []).append(pair_id)
    cameras: dict[str, tuple[ColmapCamera, ColmapCamera]] = {}  # made once a rig
    for done, (site, order) in enumerate(sorted(sites.items()), start=1):
        layers, mono_bands = _depth_layers(store, inputs["depth"], set(order))
        for pair_id in order:
            rig, maps = rigs.get(pair_id), layers.get(pair_id, {})
            found = keypoints.get(pair_id, {})
            if rig is not None and found:
                views = _cameras_of(rig, cameras)
                rows += triangulation_checks(conf, site, pair_id, rig, found, views)
            rows += object_checks(
                conf, site, pair_id, objects.get(pair_id, []), found, maps.get("fused")
            )
            rows += stereo_coverage_check(conf, site, pair_id, maps.get("stereo"))
            mono = next((maps[name] for name in MONO_MAPS if name in maps), None)
            band = mono_bands.get(pair_id)
            rows += stereo_mono_check(conf, site, pair_id, maps.get("stereo"), mono, band)
        points = np.array(sparse.get(site, []), float).reshape(-1, 3)
        rows += sfm_cloud_check(conf, site, points, clouds.get(site))
        if all(poses[pair_id]["site_ok"] for pair_id in order):
            placed = sum(bool(poses[pair_id]["registered"]) for pair_id in order)
            rows += cloud_check(site, cloud_points.get(site, 0), placed)
        if progress:
            progress(done, len(sites))
    with store.writer(
        "checks", CHECKS, stage_version=STAGE_VERSION, params=asdict(conf), inputs=refs
    ) as out:
        out.write(pa.Table.from_pylist(rows, schema=CHECKS.schema))
    return _result(out.ref, store, reused=False)


stage = Stage(STAGE, CrossCheckConfig, INPUTS, run, key, artifact="checks")
