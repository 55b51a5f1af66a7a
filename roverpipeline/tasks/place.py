"""Stage place: which pairs form each site, and where every frame of a chosen site stood.

Poses come from stereo visual odometry (`rovervision.place.odometry`, the default: each frame
from the one before through its fused range map, pycolmap's absolute pose solver), from SfM
(`rovervision.place.sfm`: pycolmap's incremental mapping over the enhanced pairs, each a rig
fixed by its two camera models) or, where they are known, from a synthetic drop's truth
(`poses="truth"`). Odometry's and SfM's are then refined by one bundle adjustment of the
whole site (`rovervision.place.adjust`), so that errors do not add up along a traverse.
Either way the site frame is the same: local level, origin at the first frame's rover
origin, x along its heading, so the two can be compared. A site that fails a placement
check keeps its rows, flagged with the reason, and is not fused downstream. Outputs `poses`
(one row per pair of the chosen sites), `site_points` (the SfM points) and `place_checks`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from roverpipeline.schemas import CHECKS, POSES, SITE_POINTS, artifact_key
from roverpipeline.storage import ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.in_flight import InFlight
from roverpipeline.tasks.readers import decode_image, fused_maps, pair_rigs, pairs_of, truth_digest
from rovervision.onnx_session import file_sha256
from rovervision.place import FramePose, PairTime, attitude_deg, group_sites, site_from_rover
from rovervision.place.adjust import (
    AdjustConfig,
    acquisitions,
    adjust_placement,
    frame_features,
)
from rovervision.place.odometry import (
    Matcher,
    MatchMemo,
    OdometryConfig,
    images_features,
    mutual_matches,
    place_by_odometry,
)
from rovervision.place.sfm import (
    PlaceCheck,
    PlaceConfig,
    Placement,
    SiteFrame,
    place_site,
    rig_cameras,
)
from rovervision.place.sites import DEFAULT_MAX_GAP_S

STAGE = "place"
# 2: frames of one acquisition (the tiles of one frame) share its pose; 3: odometry's and
# SfM's poses refined by one bundle adjustment of the site (the `adjust` config); 4: the
# adjustment's matches across frames kept by the placed poses' epipolar lines, not by a
# RANSAC of their own, and its solver stopped where an iteration takes little off the cost
STAGE_VERSION = 4
INPUTS = ("pairs", "products", "enhanced", "depth", "truth")
POSE_SOURCES = ("odometry", "sfm", "truth")


@dataclass(frozen=True)
class PlaceStageConfig:
    """How sites are formed, which are placed and how (all in the key but the threads, and
    the adjustment's settings while it is off)."""

    # "odometry", "sfm", or "truth": a synthetic drop's truth folder (the truth input). On
    # rendered traverses SfM placed 0 of the demo's 3 frames and 4 of 8 of another site (no
    # good starting pair for a rover driving along its cameras' axes); odometry placed all 8
    # within 6.7 mm
    poses: str = "odometry"
    site: str | None = None  # a site id, "START/END" (ISO times) for a window, None for all
    max_gap_s: float = DEFAULT_MAX_GAP_S
    place: PlaceConfig = field(default_factory=PlaceConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    adjust: AdjustConfig = field(default_factory=AdjustConfig)

    def __post_init__(self) -> None:
        if self.poses not in POSE_SOURCES:
            known = ", ".join(POSE_SOURCES)
            raise ValueError(f"unknown pose source {self.poses!r} (known: {known})")

    def key_params(self, truth: str | None) -> dict:
        params = asdict(self)
        params["place"].pop("threads", None)
        params["odometry"]["place"].pop("threads", None)
        params["adjust"].pop("threads", None)
        if not self.adjust.enabled:  # its other settings then change nothing
            params["adjust"] = {"enabled": False}
        return {**params, "truth": truth_poses_digest(truth) if self.poses == "truth" else None}


def truth_poses_digest(truth: str | Path | None) -> str | None:
    """What identifies the poses a truth folder gives: its options' digest and the sha256 of
    its poses table (the poses are read, so a changed table is another placement)."""
    if truth is None:
        return None
    poses = Path(truth) / "poses.parquet"
    if not poses.is_file():
        raise FileNotFoundError(f"{poses}: no poses table (a `rover-vision synth` truth folder?)")
    return f"{truth_digest(truth)}-{file_sha256(poses)}"


def _keys(conf: PlaceStageConfig, inputs: Inputs) -> tuple[dict, list[str]]:
    if conf.poses == "truth" and not inputs.get("truth"):
        raise ValueError("poses from the truth need the synthetic drop's truth folder (--truth)")
    input_keys = [inputs[name].key for name in ("pairs", "products", "enhanced", "depth")]
    return conf.key_params(inputs.get("truth")), input_keys


def key(conf: PlaceStageConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The poses key: how sites were chosen and placed, the truth's digest and the inputs."""
    params, input_keys = _keys(conf, inputs)
    return artifact_key("poses", STAGE_VERSION, params, input_keys)


def _companion_keys(params: dict, poses_key: str) -> dict[str, str]:
    """The keys of the artifacts made beside the poses (they take the poses key as input)."""
    return {
        name: artifact_key(name, STAGE_VERSION, params, [poses_key])
        for name in ("site_points", "place_checks")
    }


def chosen_sites(sites: dict[str, list[str]], times: dict[str, datetime], choice: str | None):
    """The sites `choice` names: one id, or those whose first pair falls in "START/END"."""
    if choice is None:
        return sites
    if choice in sites:
        return {choice: sites[choice]}
    if "/" in choice:
        start, end = (datetime.fromisoformat(t) for t in choice.split("/", 1))
        picked = {}
        for name, pair_ids in sites.items():
            first = times[pair_ids[0]]
            stamp = first if start.tzinfo else first.replace(tzinfo=None)
            if start <= stamp <= end:
                picked[name] = pair_ids
        return picked
    known = ", ".join(sites) or "none"
    raise LookupError(f"no site {choice!r} in this drop (its sites: {known})")


def _site_frame(poses: dict[str, FramePose], order: list[str]) -> dict[str, FramePose]:
    """Poses re-expressed in the site frame: level, origin at the first frame's rover origin,
    x along its heading."""
    first = poses[order[0]]
    yaw = attitude_deg(first.rotation)[0]
    turn = site_from_rover(-yaw, 0.0, 0.0)
    return {
        pid: FramePose(pid, turn @ p.rotation, turn @ (p.position - first.position))
        for pid, p in poses.items()
    }


def truth_poses(truth: str | Path, left_products: dict[str, str]) -> dict[str, FramePose]:
    """pair_id -> its pose in the truth's site frame, for the pairs whose left product the
    truth knows (`left_products`: pair_id -> left product id)."""
    path = Path(truth) / "poses.parquet"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no poses table (a `rover-vision synth` truth folder?)")
    rows = {r["left_product"]: r for r in pq.read_table(path).to_pylist()}
    poses = {}
    for pair_id, product in left_products.items():
        row = rows.get(product)
        if row is not None:
            rotation = np.array(row["site_from_rover"], float).reshape(3, 3)
            poses[pair_id] = FramePose(pair_id, rotation, np.array([row["x"], row["y"], row["z"]]))
    return poses


def _truth_placement(poses: dict[str, FramePose], order: list[str]) -> Placement:
    placed = [pid for pid in order if pid in poses]
    missing = len(order) - len(placed)
    check = PlaceCheck(
        "frames_placed", float(len(placed)), float(len(order)), "frames", not missing
    )
    reason = f"the truth has no pose for {missing} of {len(order)} frames" if missing else ""
    return Placement(
        poses=_site_frame(poses, placed) if placed else {},
        points=np.empty((0, 3)),
        point_errors=np.empty(0),
        checks=(check,),
        ok=not missing,
        reason=reason,
        seconds={},
    )


def _frames(store, enhanced, pair_ids: set[str], rigs, attitude, times) -> list[SiteFrame]:
    frames = []
    for pair in pairs_of(store, enhanced):
        pair_id = pair[0]["pair_id"]
        if pair_id in pair_ids and len(pair) == 2 and rigs.get(pair_id) is not None:
            left, right = (decode_image(row) for row in pair)
            roll, pitch = attitude.get(pair_id, (None, None))
            frames.append(
                SiteFrame(pair_id, left, right, rigs[pair_id], roll, pitch, times.get(pair_id))
            )
    return frames


def _odometry(conf, store, inputs, order, rigs, attitude, times) -> Placement:
    """The site's frames placed by odometry, in traverse order, through their fused maps."""
    frames = _frames(store, inputs["enhanced"], set(order), rigs, attitude, times)
    frames = {f.pair_id: f for f in frames}
    maps = fused_maps(store, inputs["depth"], set(order))
    chain = [frames[pid] for pid in order if pid in frames and pid in maps]
    ranges = [(maps[f.pair_id].range_m, maps[f.pair_id].error_m) for f in chain]
    limits = conf.odometry.place
    lefts = images_features([f.left for f in chain], limits.max_features, limits.threads)
    match = MatchMemo()  # the adjustment matches consecutive lefts again
    # odometry's left cameras are the adjustment's; a site of one acquisition needs none
    views = rig_cameras(chain) if len(acquisitions(chain)) > 1 else None
    left_cameras = [v.left for v in views] if views else None
    placement = place_by_odometry(chain, ranges, conf.odometry, lefts, match, left_cameras)
    placement = _adjusted(conf.adjust, limits, chain, placement, lefts, match, views)
    if len(chain) < len(order) and placement.ok:  # a frame with no images or map: not placed
        reason = f"{len(order) - len(chain)} of {len(order)} frames have no images or range map"
        placement = dataclasses.replace(placement, ok=False, reason=reason)
    return placement


def _adjusted(
    conf: AdjustConfig,
    limits: PlaceConfig,
    frames,
    placement,
    lefts=None,
    match: Matcher = mutual_matches,
    views=None,
):
    """The placement refined over the whole site, where asked and where it was placed
    (a flagged site is not fused: refining it would change nothing downstream)."""
    if not (conf.enabled and placement.ok):
        return placement
    features = frame_features(frames, limits.max_features, lefts, limits.threads)
    return adjust_placement(frames, placement, features, conf, limits, match, views)


def _pose_rows(site: str, order: list[str], pairs: dict, placement: Placement, method: str):
    rows = []
    for pair_id in order:
        pose = placement.poses.get(pair_id)
        rows.append(
            {
                "site_id": site,
                "pair_id": pair_id,
                "left_product_id": pairs[pair_id]["left_product_id"],
                "left_version": pairs[pair_id]["left_version"],
                "method": method,
                "registered": pose is not None,
                "site_from_rover": pose.rotation.ravel().tolist() if pose else None,
                "x": float(pose.position[0]) if pose else None,
                "y": float(pose.position[1]) if pose else None,
                "z": float(pose.position[2]) if pose else None,
                "site_ok": placement.ok,
                "site_reason": placement.reason or None,
            }
        )
    return rows


def _check_rows(site: str, placement: Placement) -> list[dict]:
    return [
        {
            "site_id": site,
            "pair_id": None,
            "check": f"place_{c.name}",
            "value": None if not np.isfinite(c.value) else float(c.value),
            "tolerance": float(c.tolerance),
            "unit": c.unit,
            "passed": bool(c.passed),
            "detail": None,
        }
        for c in placement.checks
    ]


def _result(
    store: ArtifactStore, keys: dict[str, str], *, reused: bool, crashed: int = 0
) -> StageResult:
    refs = {name: store.ref(name, key) for name, key in keys.items()}
    table = store.read_table(refs["poses"], columns=["site_id", "site_ok", "registered"])
    sites = {r["site_id"]: r["site_ok"] for r in table.to_pylist()}
    counts = {
        "sites_placed": sum(sites.values()),
        "sites_flagged": len(sites) - sum(sites.values()),
        "frames_placed": sum(table.column("registered").to_pylist()),
    }
    if crashed:
        counts["sites_native_crash"] = crashed
    return StageResult(refs, counts, reused)


def run(
    conf: PlaceStageConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """Poses of the chosen sites' frames; returns at once if placed before."""
    params, input_keys = _keys(conf, inputs)
    poses_key = output_key
    keys = {"poses": poses_key, **_companion_keys(params, poses_key)}
    if all(store.exists(name, k) for name, k in keys.items()):
        return _result(store, keys, reused=True)
    pairs_ref, products_ref, enhanced = (inputs[n] for n in ("pairs", "products", "enhanced"))
    pairs = {r["pair_id"]: r for r in store.read_table(pairs_ref).to_pylist()}
    inclinometer = {
        (r["product_id"], r["version"]): (r["roll_deg"], r["pitch_deg"])
        for r in store.read_table(
            products_ref, columns=["product_id", "version", "roll_deg", "pitch_deg"]
        ).to_pylist()
    }
    attitude = {
        pid: inclinometer.get((p["left_product_id"], p["left_version"]), (None, None))
        for pid, p in pairs.items()
    }
    times = {pid: p["left_time"] for pid, p in pairs.items()}
    sites = group_sites(
        [PairTime(pid, p["left_time"], p["station"]) for pid, p in pairs.items()], conf.max_gap_s
    )
    sites = chosen_sites(sites, times, conf.site)
    rigs = pair_rigs(store, pairs_ref)
    known = None
    if conf.poses == "truth":
        left_products = {pid: p["left_product_id"] for pid, p in pairs.items()}
        known = truth_poses(inputs["truth"], left_products)
    pose_rows, point_rows, check_rows = [], [], []
    flight = InFlight(STAGE, output_key, store, "OpenCV or pycolmap")
    for done, (site, order) in enumerate(sites.items(), start=1):
        if flight.crashed(site):
            continue
        with flight.on(site):
            if known is not None:
                placement = _truth_placement(known, order)
            elif conf.poses == "sfm":
                frames = _frames(store, enhanced, set(order), rigs, attitude, times)
                frames.sort(key=lambda f: order.index(f.pair_id))  # the adjustment's neighbours
                found = place_site(frames, conf.place)
                placement = _adjusted(conf.adjust, conf.place, frames, found)
            else:
                placement = _odometry(conf, store, inputs, order, rigs, attitude, times)
        pose_rows += _pose_rows(site, order, pairs, placement, conf.poses)
        check_rows += _check_rows(site, placement)
        for (x, y, z), error in zip(placement.points, placement.point_errors):
            point_rows.append({"site_id": site, "x": x, "y": y, "z": z, "error_px": float(error)})
        if progress:
            progress(done, len(sites))
    flight.write_skipped()
    for name, spec, rows, sources in (
        ("site_points", SITE_POINTS, point_rows, [poses_key]),
        ("place_checks", CHECKS, check_rows, [poses_key]),
        ("poses", POSES, pose_rows, input_keys),  # last: its commit marks the stage done
    ):
        with store.writer(
            name, spec, stage_version=STAGE_VERSION, params=params, inputs=sources
        ) as out:
            out.write(pa.Table.from_pylist(rows, schema=spec.schema))
    flight.clear()
    return _result(store, keys, reused=False, crashed=len(flight.skipped))


stage = Stage(STAGE, PlaceStageConfig, INPUTS, run, key, artifact="poses")
