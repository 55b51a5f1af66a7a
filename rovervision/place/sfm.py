"""Placing a site's frames: structure from motion over its stereo pairs, in the site frame.

Every frame is a two-camera rig whose relative pose and intrinsics come from the pair's
camera models and stay fixed, so COLMAP's reconstruction is metric. OpenCV finds SIFT
features, written into a COLMAP database; COLMAP matches, verifies and maps. The result
is then checked: every frame registered, the mapped stereo baseline equal to the rig's (a
wrong scale is a known COLMAP failure, colmap/colmap#3529; it is reported, never rescaled
away) and each frame's roll and pitch equal to its inclinometer's.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from rovervision.camera.rig import StereoRig
from rovervision.place.colmap import ColmapCamera, colmap_camera, sift_features
from rovervision.place.poses import FramePose, attitude_deg, level_rotation

_BORDER_PX = 4  # features this close to a resampled image's empty border are dropped
_SIDES = ("left", "right")


@dataclass(frozen=True)
class SiteFrame:
    """One stereo pair of a site, as placing needs it."""

    pair_id: str
    left: np.ndarray  # uint8 (H, W) grey image (the enhanced left image)
    right: np.ndarray
    rig: StereoRig  # the pair's own models, rover frame, metres
    roll_deg: float | None = None  # inclinometer, from the labels
    pitch_deg: float | None = None
    taken_at: datetime | None = None  # the left image's time, where the label gives it


@dataclass(frozen=True)
class PlaceConfig:
    """How a site is placed and checked."""

    # Per image. Feature extraction grows with this number and matching with its square;
    # benchmarks/reconstruct.py times placement by SfM.
    max_features: int = 4096
    # Sites of up to this many frames match every image with every other; larger ones match
    # each frame with the next `sequential_overlap` frames (and its own two images).
    exhaustive_max_frames: int = 10
    sequential_overlap: int = 3
    min_registered_share: float = 1.0  # of the frames, in the one model kept
    # Points each placed frame must share with the other frames: fewer place it on little
    # evidence (correctly placed frames of rendered traverses shared 60 to 500).
    min_tie_points: int = 50
    baseline_tolerance: float = 0.005  # relative
    attitude_tolerance_deg: float = 1.0
    threads: int = 2
    seed: int = 0  # of RANSAC and mapping, so that runs repeat


@dataclass(frozen=True)
class PlaceCheck:
    """One check of a placement: `passed` says whether `value` keeps within `tolerance`
    (at most it for an error, at least it for the registered share)."""

    name: str
    value: float
    tolerance: float
    unit: str
    passed: bool


@dataclass(frozen=True, eq=False)
class Placement:
    """Where a site's frames stood, and whether the placement can be trusted."""

    poses: dict[str, FramePose]  # registered frames only, site frame
    points: np.ndarray  # (N, 3) sparse SfM points, site frame, metres
    point_errors: np.ndarray  # (N,) reprojection error px
    checks: tuple[PlaceCheck, ...]
    ok: bool
    reason: str  # "" when ok, else why (first failed check, or "mapping failed: ...")
    seconds: dict[str, float]  # features, matching, mapping


def _at_most(name: str, value: float, tolerance: float, unit: str) -> PlaceCheck:
    return PlaceCheck(name, float(value), float(tolerance), unit, bool(abs(value) <= tolerance))


def placement_checks(
    frames: Sequence[SiteFrame],
    poses: dict[str, FramePose],
    tie_points: dict[str, int],
    mapped_baselines: dict[str, float],
    conf: PlaceConfig = PlaceConfig(),
) -> tuple[PlaceCheck, ...]:
    """The checks of a placement: registered share; the fewest points a placed frame shares
    with the other frames (`tie_points`, per pair id); the mapped baseline (the median over
    the frames of mapped / rig baseline - 1); the worst roll or pitch difference from the
    inclinometer (frames after the first placed one, where the labels give it). The last
    two are left out where no frame gives them a value."""
    share = len(poses) / len(frames)
    registered = share >= conf.min_registered_share
    checks = [PlaceCheck("registered", share, conf.min_registered_share, "share", registered)]
    fewest = min((tie_points.get(pair_id, 0) for pair_id in poses), default=0)
    tied = fewest >= conf.min_tie_points
    checks.append(PlaceCheck("tie_points", fewest, conf.min_tie_points, "points", tied))
    ratios = [
        mapped_baselines[f.pair_id] / f.rig.baseline
        for f in frames
        if f.pair_id in mapped_baselines
    ]
    if ratios:
        error = float(np.median(ratios)) - 1.0
        checks.append(_at_most("baseline", error, conf.baseline_tolerance, "relative"))
    checks.extend(attitude_check(frames, poses, conf))
    return tuple(checks)


def attitude_check(
    frames: Sequence[SiteFrame], poses: dict[str, FramePose], conf: PlaceConfig = PlaceConfig()
) -> tuple[PlaceCheck, ...]:
    """The worst roll or pitch difference from the inclinometer (frames after the first placed
    one), or none where no frame gives one; apart so that refined poses can be checked again."""
    placed = [f for f in frames if f.pair_id in poses]
    deviations = []
    for frame in placed[1:]:
        _, pitch, roll = attitude_deg(poses[frame.pair_id].rotation)
        for mapped, measured in ((pitch, frame.pitch_deg), (roll, frame.roll_deg)):
            if measured is not None:
                deviations.append(abs(mapped - measured))
    if not deviations:
        return ()
    return (_at_most("attitude", max(deviations), conf.attitude_tolerance_deg, "deg"),)


def first_failure(checks: Sequence[PlaceCheck]) -> str:
    """Why the first failed check failed, or "" when all passed."""
    for check in checks:
        if not check.passed:
            return (
                f"{check.name} check failed: {check.value:.6g} {check.unit}, "
                f"tolerance {check.tolerance:g} {check.unit}"
            )
    return ""


def _failed(reason: str, seconds: dict[str, float] | None = None) -> Placement:
    return Placement({}, np.zeros((0, 3)), np.zeros(0), (), False, reason, seconds or {})


def _frame_problem(frames: Sequence[SiteFrame]) -> str:
    """Why these frames cannot be placed, or ""."""
    if len(frames) < 2:
        return f"a site needs at least 2 frames, got {len(frames)}"
    ids = [f.pair_id for f in frames]
    if len(set(ids)) != len(ids):
        return "pair ids repeat: " + ", ".join(sorted({i for i in ids if ids.count(i) > 1}))
    for frame in frames:
        for side in _SIDES:
            image, model = getattr(frame, side), getattr(frame.rig, side)
            if image.dtype != np.uint8 or image.ndim != 2:
                return f"{frame.pair_id}: the {side} image is not a grey uint8 image"
            if model.image_size != (image.shape[1], image.shape[0]):
                return (
                    f"{frame.pair_id}: the {side} image is {image.shape[1]}x{image.shape[0]} "
                    f"but its model's is {model.image_size}"
                )
    return ""


@dataclass(frozen=True)
class RigCameras:
    """The COLMAP cameras of one distinct rig; its images are named f"{prefix}left/..." and
    f"{prefix}right/...", so that COLMAP's rig config groups each pair into one frame."""

    left: ColmapCamera
    right: ColmapCamera
    prefix: str

    def image_name(self, side: str, index: int) -> str:
        return f"{self.prefix}{side}/{index:04d}.png"

    def config(self) -> pycolmap.RigConfig:
        right_from_left = self.right.cam_from_rig * self.left.cam_from_rig.inverse()
        return pycolmap.RigConfig(
            cameras=[
                pycolmap.RigConfigCamera(ref_sensor=True, image_prefix=f"{self.prefix}left/"),
                pycolmap.RigConfigCamera(
                    image_prefix=f"{self.prefix}right/", cam_from_rig=right_from_left
                ),
            ]
        )


def rig_cameras(frames: Sequence[SiteFrame]) -> list[RigCameras]:
    """Per frame, the cameras of its rig (frames with the same models share them)."""
    by_rig: dict[str, RigCameras] = {}
    for frame in frames:
        key = frame.rig.rig_id
        if key not in by_rig:
            n = len(by_rig)
            by_rig[key] = RigCameras(
                colmap_camera(frame.rig.left, camera_id=2 * n + 1),
                colmap_camera(frame.rig.right, camera_id=2 * n + 2),
                f"rig{n}/",
            )
    return [by_rig[frame.rig.rig_id] for frame in frames]


def _feature_mask(camera: ColmapCamera) -> np.ndarray | None:
    """Where a resampled image holds original pixels, away from the empty border."""
    if camera.linearized is None:
        return None
    inside = np.all(camera.linearized.source_map >= 0, axis=2).astype(np.uint8)
    return cv2.erode(inside, np.ones((2 * _BORDER_PX + 1,) * 2, np.uint8))


def _write_database(
    path: Path, frames: Sequence[SiteFrame], cameras: list[RigCameras], max_features: int
) -> dict[str, int]:
    """Cameras, images, features and rigs into a new database; image name -> frame index."""
    masks: dict[int, np.ndarray | None] = {}
    names: dict[str, int] = {}
    with pycolmap.Database.open(path) as db:
        for index, (frame, views) in enumerate(zip(frames, cameras)):
            for side in _SIDES:
                camera = getattr(views, side)
                camera_id = camera.camera.camera_id
                if camera_id not in masks:
                    db.write_camera(camera.camera, use_camera_id=True)
                    masks[camera_id] = _feature_mask(camera)
                name = views.image_name(side, index)
                image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
                keypoints, descriptors = sift_features(
                    camera.image(getattr(frame, side)), max_features, masks[camera_id]
                )
                db.write_keypoints(image_id, keypoints)
                db.write_descriptors(
                    image_id,
                    pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, descriptors),
                )
                names[name] = index
        distinct = {c.prefix: c for c in cameras}.values()
        pycolmap.apply_rig_config([c.config() for c in distinct], db)
    return names


def _image_pairs(cameras: list[RigCameras], conf: PlaceConfig) -> list[tuple[str, str]]:
    """Which images are matched: each pair's own two, and every image of a frame with every
    image of the frames within reach (all of them in a small site)."""
    count = len(cameras)
    reach = count if count <= conf.exhaustive_max_frames else conf.sequential_overlap
    pairs = []
    for i in range(count):
        pairs.append((cameras[i].image_name("left", i), cameras[i].image_name("right", i)))
        for j in range(i + 1, min(count, i + reach + 1)):
            pairs.extend(
                (cameras[i].image_name(a, i), cameras[j].image_name(b, j))
                for a in _SIDES
                for b in _SIDES
            )
    return pairs


def _match(database: Path, pair_list: Path, cameras: list[RigCameras], conf: PlaceConfig):
    pair_list.write_text("".join(f"{a} {b}\n" for a, b in _image_pairs(cameras, conf)))
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = conf.seed
    pycolmap.match_image_pairs(
        database,
        matching_options=pycolmap.FeatureMatchingOptions(num_threads=conf.threads),
        pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pair_list),
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )
    _drop_uncalibrated(database)


def _drop_uncalibrated(database: Path) -> None:
    """Forget the verified matches of image pairs that fit a fundamental matrix but no
    essential matrix of the known cameras: with the intrinsics fixed they are suspect. On
    rendered traverses every such pair was weak, and some were wrong throughout (119
    consistent matches between images 2 m apart, which put a frame 1.7 m off its place)."""
    with pycolmap.Database.open(database) as db:
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries):
            if geometry.config == pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED:
                db.delete_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id))


def _mapping_options(conf: PlaceConfig) -> pycolmap.IncrementalPipelineOptions:
    """Intrinsics and the rig fixed: COLMAP refines frame poses and points only."""
    options = pycolmap.IncrementalPipelineOptions(
        ba_refine_sensor_from_rig=False,
        ba_refine_focal_length=False,
        ba_refine_principal_point=False,
        ba_refine_extra_params=False,
        extract_colors=False,
        num_threads=conf.threads,
        random_seed=conf.seed,
    )
    options.mapper.abs_pose_refine_focal_length = False
    options.mapper.abs_pose_refine_extra_params = False
    # a rover drives along its cameras' axes, and its frames see each other at small angles:
    # with COLMAP's 16 degrees the only pairs left to start from are wrong ones (a rendered
    # traverse started from a frame pitched 70 degrees off its inclinometer); at 4 it starts
    # right
    options.mapper.init_min_tri_angle = 4.0
    return options


def _matrix(rigid: pycolmap.Rigid3d) -> np.ndarray:
    out = np.eye(4)
    out[:3] = rigid.matrix()
    return out


def _rover_from_world(
    model: pycolmap.Reconstruction, names: dict[str, int], cameras: list[RigCameras]
) -> dict[int, np.ndarray]:
    """Frame index -> 4x4 rover_from_world of each frame whose left image is registered."""
    poses = {}
    for image in model.images.values():
        if image.has_pose and "/left/" in image.name:
            index = names[image.name]
            left_from_rover = _matrix(cameras[index].left.cam_from_rig)
            poses[index] = np.linalg.solve(left_from_rover, _matrix(image.cam_from_world()))
    return poses


def _mapped_baselines(model: pycolmap.Reconstruction, names: dict[str, int]) -> dict[int, float]:
    """Frame index -> distance between its two mapped camera centres."""
    centres: dict[int, dict[str, np.ndarray]] = {}
    for image in model.images.values():
        if image.has_pose:
            side = "left" if "/left/" in image.name else "right"
            centres.setdefault(names[image.name], {})[side] = image.projection_center()
    return {
        i: float(np.linalg.norm(c["right"] - c["left"])) for i, c in centres.items() if len(c) == 2
    }


def _tie_points(model: pycolmap.Reconstruction, names: dict[str, int]) -> dict[int, int]:
    """Frame index -> how many of the points its images see are seen from another frame too."""
    frame_of = {image_id: names[image.name] for image_id, image in model.images.items()}
    counts: dict[int, int] = {}
    for point in model.points3D.values():
        seen = {frame_of[element.image_id] for element in point.track.elements}
        if len(seen) > 1:
            for index in seen:
                counts[index] = counts.get(index, 0) + 1
    return counts


@contextmanager
def _quiet_colmap():
    """COLMAP's errors only: it logs hundreds of lines a placement to stderr (a process-wide
    setting, put back as it was)."""
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 2)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def _map(frames: Sequence[SiteFrame], conf: PlaceConfig, seconds: dict[str, float]):
    """COLMAP's largest model (None if it made none), image name -> frame index, cameras."""
    with _quiet_colmap(), tempfile.TemporaryDirectory(prefix="rovervision-sfm-") as folder:
        tmp = Path(folder)
        database = tmp / "database.db"
        start = time.perf_counter()
        cameras = rig_cameras(frames)
        names = _write_database(database, frames, cameras, conf.max_features)
        seconds["features"] = time.perf_counter() - start
        start = time.perf_counter()
        _match(database, tmp / "pairs.txt", cameras, conf)
        seconds["matching"] = time.perf_counter() - start
        start = time.perf_counter()
        (tmp / "sparse").mkdir()
        models = pycolmap.incremental_mapping(database, tmp, tmp / "sparse", _mapping_options(conf))
        seconds["mapping"] = time.perf_counter() - start
    model = max(models.values(), key=lambda m: m.num_reg_frames(), default=None)
    return model, names, cameras


def place_site(frames: Sequence[SiteFrame], conf: PlaceConfig = PlaceConfig()) -> Placement:
    """Each frame's rover pose in the site frame: local level at the first registered frame
    (origin its rover origin, yaw 0, tilted by its inclinometer roll and pitch, 0 where
    missing). A site that cannot be placed or fails a check comes back with ok False and
    the reason; nothing is raised for problems of the data.
    """
    problem = _frame_problem(frames)
    if problem:
        return _failed(problem)
    seconds: dict[str, float] = {}
    try:
        model, names, cameras = _map(frames, conf, seconds)
    except (RuntimeError, ValueError) as error:  # how pycolmap reports COLMAP's failures
        return _failed(f"mapping failed: {error}", seconds)
    rover_from_world = _rover_from_world(model, names, cameras) if model is not None else {}
    if not rover_from_world:
        return _failed("mapping failed: COLMAP made no model", seconds)
    first = frames[min(rover_from_world)]
    site_from_world = np.eye(4)
    site_from_world[:3, :3] = level_rotation(first.pitch_deg or 0.0, first.roll_deg or 0.0)
    site_from_world = site_from_world @ rover_from_world[min(rover_from_world)]
    poses = {}
    for index in sorted(rover_from_world):
        site_from_rover = site_from_world @ np.linalg.inv(rover_from_world[index])
        pair_id = frames[index].pair_id
        poses[pair_id] = FramePose(pair_id, site_from_rover[:3, :3], site_from_rover[:3, 3])
    points3d = list(model.points3D.values())
    xyz = np.array([p.xyz for p in points3d], dtype=np.float64).reshape(-1, 3)
    tie_points = {frames[i].pair_id: n for i, n in _tie_points(model, names).items()}
    baselines = {frames[i].pair_id: b for i, b in _mapped_baselines(model, names).items()}
    checks = placement_checks(frames, poses, tie_points, baselines, conf)
    reason = first_failure(checks)
    return Placement(
        poses=poses,
        points=xyz @ site_from_world[:3, :3].T + site_from_world[:3, 3],
        point_errors=np.array([p.error for p in points3d], dtype=np.float64),
        checks=checks,
        ok=not reason,
        reason=reason,
        seconds=seconds,
    )
