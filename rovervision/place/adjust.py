"""A site's placement refined over the whole site: one bundle adjustment of every frame.

Odometry chains each frame from the one before, so its errors add up along a traverse. Here
the SIFT features of every frame's two images are tied into tracks (each pair's own two
images, and each frame with the frames of the next acquisitions), their points are
triangulated with the placed poses, and pycolmap's bundle adjustment refines all poses and
points at once against every observation. Each acquisition is one COLMAP frame of a rig
whose cameras are posed by their CAHV models; the rig, the intrinsics and the first
acquisition's pose (the site frame) stay fixed, so the stereo baselines hold the scale.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pycolmap
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from rovervision.place.colmap import ColmapCamera
from rovervision.place.odometry import Matcher, images_features, mutual_matches, one_acquisition
from rovervision.place.poses import FramePose
from rovervision.place.sfm import (
    PlaceCheck,
    PlaceConfig,
    Placement,
    RigCameras,
    SiteFrame,
    attitude_check,
    first_failure,
    rig_cameras,
)

Features = tuple[np.ndarray, np.ndarray]  # JPL pixels (N, 2) of an image, descriptors (N, 128)
_SIDES = ("left", "right")


@dataclass(frozen=True)
class AdjustConfig:
    """Whether placed poses are adjusted, and how tracks are made and weighed."""

    enabled: bool = True
    reach: int = 2  # each acquisition's images are matched with those of the next `reach`
    # verification: a match's distance from the epipolar line of the placed poses
    max_epipolar_px: float = 2.0
    # observations this far from their point's projection with the placed poses are dropped
    # (lenient: the placed poses are what is being corrected)
    max_reprojection_px: float = 4.0
    loss_scale_px: float = 1.0  # Cauchy loss: residuals beyond it weigh less and less
    # The solver stops when an iteration lowers the cost by less than this share of it.
    # COLMAP's 0 runs on until the gradient vanishes, through iterations that each move
    # the poses by micrometres.
    function_tolerance: float = 1e-5
    min_points: int = 50  # fewer points tied across acquisitions: the adjustment fails
    max_median_px: float = 0.5  # the check: median reprojection error after adjustment
    threads: int = 2


@dataclass(frozen=True, eq=False)
class Tracks:
    """Points seen from more than one acquisition, and their observations."""

    points: np.ndarray  # (P, 3) site frame, metres
    point: np.ndarray  # (N,) the point each observation sees
    image: np.ndarray  # (N,) 2 * frame index + side (0 left, 1 right)
    xy: np.ndarray  # (N, 2) COLMAP pixels of the image COLMAP sees


def frame_features(
    frames: Sequence[SiteFrame],
    max_features: int,
    lefts: Sequence[Features] | None = None,
    threads: int = 1,
) -> list[tuple[Features, Features]]:
    """Each frame's (left, right) `image_features`, `threads` images at a time; the left
    ones from `lefts` where the caller has them (odometry's, of the same images and count)."""
    lefts = lefts or images_features([f.left for f in frames], max_features, threads)
    rights = images_features([f.right for f in frames], max_features, threads)
    return list(zip(lefts, rights))


def acquisitions(frames: Sequence[SiteFrame]) -> list[list[int]]:
    """Frame indices grouped by acquisition (consecutive frames of one moment: the tiles of
    one Mars 2020 frame), which share one rover pose."""
    groups: list[list[int]] = []
    for index, frame in enumerate(frames):
        if groups and one_acquisition(frames[groups[-1][-1]], frame):
            groups[-1].append(index)
        else:
            groups.append([index])
    return groups


def _matrix(rigid: pycolmap.Rigid3d) -> np.ndarray:
    out = np.eye(4)
    out[:3] = rigid.matrix()
    return out


def _camera(views: RigCameras, side: int) -> ColmapCamera:
    return getattr(views, _SIDES[side])


def _epipolar_px(a: ColmapCamera, a_xy, b: ColmapCamera, b_xy, b_from_a, pairs) -> np.ndarray:
    """Each match's distance (px, Sampson's) from the epipolar line that the pose of camera
    b from camera a (4x4) puts it on."""
    essential = pycolmap.essential_matrix_from_pose(pycolmap.Rigid3d(b_from_a[:3]))
    rays_a = a.camera.cam_from_img(a_xy[pairs[:, 0]])
    rays_b = b.camera.cam_from_img(b_xy[pairs[:, 1]])
    squared = np.asarray(pycolmap.compute_squared_sampson_error(rays_a, rays_b, essential))
    return np.sqrt(squared) * a.camera.mean_focal_length()


def _matched(match: Matcher, descriptors_a, descriptors_b, a_xy, b_xy) -> np.ndarray:
    """Mutual matches whose keypoints both have COLMAP pixels."""
    pairs = match(descriptors_a, descriptors_b)
    keep = np.isfinite(a_xy[pairs[:, 0]]).all(axis=1) & np.isfinite(b_xy[pairs[:, 1]]).all(axis=1)
    return pairs[keep]


def _image_pairs(n_frames: int, groups, reach: int) -> list[tuple[int, int]]:
    """(image a, image b) of every pair matched: each pair's own two images, and the left
    (right) images of each frame with the left (right) images of the frames of the next
    `reach` acquisitions."""
    out = [(2 * index, 2 * index + 1) for index in range(n_frames)]
    for g, group in enumerate(groups):
        later = [j for other in groups[g + 1 : g + 1 + reach] for j in other]
        out += [(2 * i + side, 2 * j + side) for i in group for j in later for side in (0, 1)]
    return out


def _verified_matches(views, features, xy, groups, cams, conf: AdjustConfig, match: Matcher):
    """(image a, image b, (M, 2) keypoint indices) of every image pair `_image_pairs` names,
    each match within `max_epipolar_px` of the epipolar line of the placed poses (`cams`,
    each image's cam_from_site): within a pair that is the rig's own geometry, across
    frames the placement's. The adjustment corrects the placed poses by far less than a
    pixel of epipolar distance, while a RANSAC of the essential matrix on two frames that
    share few matches can settle on a model of its own."""
    out = []
    for a, b in _image_pairs(len(features), groups, conf.reach):
        (i, side_a), (j, side_b) = divmod(a, 2), divmod(b, 2)
        pairs = _matched(match, features[i][side_a][1], features[j][side_b][1], xy[a], xy[b])
        camera_a, camera_b = _camera(views[i], side_a), _camera(views[j], side_b)
        b_from_a = cams[b] @ np.linalg.inv(cams[a])
        epipolar = _epipolar_px(camera_a, xy[a], camera_b, xy[b], b_from_a, pairs)
        out.append((a, b, pairs[epipolar <= conf.max_epipolar_px]))
    return out


def _components(matches, counts: np.ndarray, group_of_image: np.ndarray):
    """Keypoints tied by the matches into tracks, sorted by track: (track, image, keypoint)
    arrays, a keypoint numbered through all images in turn; the tracks that see one image
    twice (an inconsistent match) or only one acquisition dropped."""
    offsets = np.concatenate([[0], np.cumsum(counts)])
    edges = [
        np.column_stack([offsets[a] + pairs[:, 0], offsets[b] + pairs[:, 1]])
        for a, b, pairs in matches
    ]
    edges = np.concatenate([np.zeros((0, 2), int), *edges]).astype(int)
    total = int(offsets[-1])
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(total, total))
    labels = connected_components(graph, directed=False)[1]
    nodes = np.unique(edges)
    image = np.searchsorted(offsets, nodes, side="right") - 1
    track = labels[nodes]
    order = np.lexsort((image, track))
    nodes, image, track = nodes[order], image[order], track[order]
    repeated = track[1:][(track[1:] == track[:-1]) & (image[1:] == image[:-1])]
    spans = np.unique(np.column_stack([track, group_of_image[image]]), axis=0)[:, 0]
    tracks, seen = np.unique(spans, return_counts=True)
    keep = np.isin(track, tracks[seen >= 2]) & ~np.isin(track, repeated)
    return track[keep], image[keep], nodes[keep]


def _cams_from_site(views, groups, rover_from_site) -> np.ndarray:
    """(2 * frames, 4, 4): each image's cam_from_site."""
    out = np.zeros((2 * len(views), 4, 4))
    for group, pose in zip(groups, rover_from_site):
        for i in group:
            for side in (0, 1):
                out[2 * i + side] = _matrix(_camera(views[i], side).cam_from_rig) @ pose
    return out


def _reprojection_px(points, point, image, xy, cams_from_site, params) -> np.ndarray:
    """Each observation's distance (px) from its point's projection; inf behind the camera."""
    poses = cams_from_site[image]
    in_camera = np.einsum("nij,nj->ni", poses[:, :3, :3], points[point]) + poses[:, :3, 3]
    depth = in_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = params[image][:, :2] * in_camera[:, :2] / depth[:, None] + params[image][:, 2:]
        errors = np.linalg.norm(projected - xy, axis=1)
    errors[~(depth > 0)] = np.inf
    return errors


def _params(views) -> np.ndarray:
    """(2 * frames, 4): each image's PINHOLE fx, fy, cx, cy."""
    return np.array([_camera(v, side).camera.params for v in views for side in (0, 1)])


def _tracks(views, features, groups, rover_from_site, conf: AdjustConfig, match: Matcher) -> Tracks:
    """The verified matches tied into tracks, each point triangulated from all its
    observations with the placed poses; observations far from their point are dropped."""
    xy = [
        _camera(views[i], side).colmap_pixels(pair[side][0])
        for i, pair in enumerate(features)
        for side in (0, 1)
    ]
    group_of_image = np.zeros(len(xy), int)
    for g, group in enumerate(groups):
        for i in group:
            group_of_image[[2 * i, 2 * i + 1]] = g
    cams = _cams_from_site(views, groups, rover_from_site)
    matches = _verified_matches(views, features, xy, groups, cams, conf, match)
    track, image, keypoint = _components(matches, np.array([len(p) for p in xy]), group_of_image)
    observed = np.concatenate(xy)[keypoint]
    params = _params(views)
    rays = np.column_stack(
        [(observed - params[image][:, 2:]) / params[image][:, :2], np.ones(len(image))]
    )
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    starts = np.flatnonzero(np.r_[True, track[1:] != track[:-1]])
    points = np.full((len(starts), 3), np.nan)
    for p, (start, end) in enumerate(zip(starts, np.r_[starts[1:], len(track)])):
        found = pycolmap.triangulate_multi_view_point(
            list(cams[image[start:end], :3]), rays[start:end]
        )
        if found is not None:
            points[p] = np.ravel(found)
    point = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(track)]))
    errors = _reprojection_px(np.nan_to_num(points), point, image, observed, cams, params)
    kept = (errors <= conf.max_reprojection_px) & np.isfinite(points[point]).all(axis=1)
    spans = np.unique(np.column_stack([point[kept], group_of_image[image[kept]]]), axis=0)[:, 0]
    tied, seen = np.unique(spans, return_counts=True)
    kept &= np.isin(point, tied[seen >= 2])
    used, point = np.unique(point[kept], return_inverse=True)
    return Tracks(points[used], point, image[kept], observed[kept])


def _reconstruction(views, groups, rover_from_site, tracks: Tracks):
    """The site as a pycolmap Reconstruction: one rig per distinct set of models an
    acquisition holds (the first pair's left camera its reference sensor), one frame per
    acquisition, one image per camera of it; and (its point ids in track order)."""
    reconstruction = pycolmap.Reconstruction()
    rigs: dict[tuple[str, ...], tuple[int, list[int]]] = {}
    for g, group in enumerate(groups):
        signature = tuple(views[i].prefix for i in group)
        if signature not in rigs:
            rig = pycolmap.Rig(rig_id=len(rigs) + 1)
            reference = views[group[0]].left.cam_from_rig
            ids = []
            for i in group:
                for side in (0, 1):
                    model = _camera(views[i], side)
                    camera = pycolmap.Camera(
                        model="PINHOLE",
                        width=model.camera.width,
                        height=model.camera.height,
                        params=model.camera.params,
                        camera_id=reconstruction.num_cameras() + 1,
                    )
                    reconstruction.add_camera(camera)
                    if not ids:
                        rig.add_ref_sensor(camera.sensor_id)
                    else:
                        rig.add_sensor(camera.sensor_id, model.cam_from_rig * reference.inverse())
                    ids.append(camera.camera_id)
            reconstruction.add_rig(rig)
            rigs[signature] = (rig.rig_id, ids)
        rig_id, ids = rigs[signature]
        rig_from_site = _matrix(views[group[0]].left.cam_from_rig) @ rover_from_site[g]
        frame = pycolmap.Frame(
            frame_id=g + 1, rig_id=rig_id, rig_from_world=pycolmap.Rigid3d(rig_from_site[:3])
        )
        images = []
        for position, i in enumerate(group):
            for side in (0, 1):
                k = 2 * i + side
                image = pycolmap.Image(
                    name=f"{k}",
                    keypoints=tracks.xy[tracks.image == k],
                    camera_id=ids[2 * position + side],
                    image_id=k + 1,
                )
                image.frame_id = frame.frame_id
                frame.add_data_id(image.data_id)
                images.append(image)
        reconstruction.add_frame(frame)
        for image in images:
            reconstruction.add_image(image)
    local = np.zeros(len(tracks.image), int)  # each observation's index in its image
    for k in np.unique(tracks.image):
        local[tracks.image == k] = np.arange(np.sum(tracks.image == k))
    order = np.argsort(tracks.point, kind="stable")
    starts = np.searchsorted(tracks.point[order], np.arange(len(tracks.points) + 1))
    point_ids = []
    for p, xyz in enumerate(tracks.points):
        seen = order[starts[p] : starts[p + 1]]
        elements = [pycolmap.TrackElement(int(tracks.image[n]) + 1, int(local[n])) for n in seen]
        point_ids.append(reconstruction.add_point3D(xyz, pycolmap.Track(elements)))
    return reconstruction, point_ids


def bundle_adjust(
    views: Sequence[RigCameras],
    groups: Sequence[Sequence[int]],
    rover_from_site: Sequence[np.ndarray],
    tracks: Tracks,
    conf: AdjustConfig = AdjustConfig(),
):
    """Every acquisition's rover_from_site (4x4) but the first's (held) refined with the
    points against the observations, and each observation's reprojection error (px) after;
    None when the solver finds no usable solution. `views` are each frame's cameras,
    `groups` the frame indices of each acquisition."""
    reconstruction, point_ids = _reconstruction(views, groups, rover_from_site, tracks)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.images:
        config.add_image(image_id)
    for camera_id in reconstruction.cameras:
        config.set_constant_cam_intrinsics(camera_id)
    config.set_constant_rig_from_world_pose(1)  # the site frame
    options = pycolmap.BundleAdjustmentOptions(
        refine_focal_length=False,
        refine_principal_point=False,
        refine_extra_params=False,
        refine_sensor_from_rig=False,
        print_summary=False,
    )
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = conf.loss_scale_px
    options.ceres.solver_options.num_threads = conf.threads
    options.ceres.solver_options.function_tolerance = conf.function_tolerance
    summary = pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()
    if not summary.is_solution_usable():
        return None
    refined = [np.asarray(rover_from_site[0], float)]
    for g, group in enumerate(groups[1:], start=2):
        left_from_rover = _matrix(views[group[0]].left.cam_from_rig)
        rig_from_site = _matrix(reconstruction.frame(g).rig_from_world)
        refined.append(np.linalg.solve(left_from_rover, rig_from_site))
    points = np.array([reconstruction.point3D(i).xyz for i in point_ids]).reshape(-1, 3)
    cams = _cams_from_site(views, groups, refined)
    errors = _reprojection_px(points, tracks.point, tracks.image, tracks.xy, cams, _params(views))
    return refined, errors


def _rover_from_site(pose: FramePose) -> np.ndarray:
    site_from_rover = np.eye(4)
    site_from_rover[:3, :3], site_from_rover[:3, 3] = pose.rotation, pose.position
    return np.linalg.inv(site_from_rover)


def adjust_placement(
    frames: Sequence[SiteFrame],
    placement: Placement,
    features: Sequence[tuple[Features, Features]],
    conf: AdjustConfig = AdjustConfig(),
    place: PlaceConfig | None = None,
    match: Matcher = mutual_matches,
    views: Sequence[RigCameras] | None = None,
) -> Placement:
    """`placement` of `frames` (traverse order; `features` each frame's, as `frame_features`
    gives them) refined by one bundle adjustment of its placed frames, with an
    `adjust_reprojection` check (the median error after; NaN and failed where the frames
    share too few points or the solver fails, the poses then kept) and the attitude check
    (`place`'s tolerance, PlaceConfig's by default) taken again; `match` matches the
    features (odometry's `MatchMemo`, where it matched them before); `views`, each frame's
    `rig_cameras` where the caller made them. A placement of one acquisition comes back as
    it was."""
    start = time.perf_counter()
    placed = [i for i, f in enumerate(frames) if f.pair_id in placement.poses]
    views = [views[i] for i in placed] if views is not None else None
    frames, features = [frames[i] for i in placed], [features[i] for i in placed]
    groups = acquisitions(frames)
    if len(groups) < 2:
        return placement
    views = views or rig_cameras(frames)
    initial = [_rover_from_site(placement.poses[frames[g[0]].pair_id]) for g in groups]
    tracks = _tracks(views, features, groups, initial, conf, match)
    found = None
    if len(tracks.points) >= conf.min_points:
        found = bundle_adjust(views, groups, initial, tracks, conf)
    poses, median = dict(placement.poses), float("nan")
    if found is not None:
        refined, errors = found
        median = float(np.median(errors))
        for g, group in enumerate(groups[1:], start=1):
            site_from_rover = np.linalg.inv(refined[g])
            for i in group:
                pair_id = frames[i].pair_id
                poses[pair_id] = FramePose(
                    pair_id, site_from_rover[:3, :3].copy(), site_from_rover[:3, 3].copy()
                )
    passed = bool(median <= conf.max_median_px)
    check = PlaceCheck("adjust_reprojection", median, conf.max_median_px, "px", passed)
    kept = tuple(c for c in placement.checks if c.name != "attitude")
    checks = (*kept, *attitude_check(frames, poses, place or PlaceConfig()), check)
    reason = first_failure(checks)
    seconds = {**placement.seconds, "adjustment": time.perf_counter() - start}
    return dataclasses.replace(
        placement, poses=poses, checks=checks, ok=not reason, reason=reason, seconds=seconds
    )
