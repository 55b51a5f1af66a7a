"""A site's frames fused: the renderer's true ranges of three frames, placed with the true poses,
must give one surface; the merge, the mesh and the PLY files must keep it."""

from __future__ import annotations

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from scipy.spatial import cKDTree

from roverpipeline.synth.generate import SynthOptions
from rovervision.camera import read_model
from rovervision.depth import MONO, STEREO, RangeMap
from rovervision.fuse import (
    CloudConfig,
    MeshConfig,
    SiteCloud,
    cloud_from_ply_bytes,
    cloud_to_ply_bytes,
    frame_points,
    merge_clouds,
    mesh_cloud,
    mesh_from_ply_bytes,
    mesh_to_ply_bytes,
    read_cloud_ply,
    read_mesh_ply,
    write_cloud_ply,
    write_mesh_ply,
)
from rovervision.fuse.cloud import voxel_merge
from rovervision.place import FramePose

MAX_RANGE_M = 6.0
STRIDE = 2


@pytest.fixture(scope="module")
def site(synth_drop):
    """Points of three rendered 512x512 frames of one site (true ranges, a stereo-like band
    growing with range squared) and each frame's left camera centre. The drop is the one
    reconstruction tests render (conftest's site_before_placement): supersampling changes the
    pictures, not the truth."""
    root = synth_drop(SynthOptions(sites=1, frames=3, seed=41, size=(512, 512), supersample=True))
    truth, drop = root / "truth", root / "nav"
    left = read_model(next((truth / "rig").glob("left.*")), units="m")
    clouds, viewpoints = [], {}
    for row in pq.read_table(truth / "poses.parquet").to_pylist():
        pose = FramePose(
            row["left_product"],
            np.reshape(row["site_from_rover"], (3, 3)),
            np.array([row["x"], row["y"], row["z"]]),
        )
        camera = pose.camera(left)
        with np.load(truth / "frames" / f"{row['left_product']}.npz") as frame:
            range_m = frame["range"]
        (image_path,) = drop.glob(f"data/calibrated/*/{row['left_product']}.png")
        image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
        depth = RangeMap.from_layers(range_m, 0.001 * range_m**2, STEREO)
        clouds.append(
            frame_points(depth, camera, image, row["frame"], stride=STRIDE, max_range_m=MAX_RANGE_M)
        )
        viewpoints[row["frame"]] = camera.center
    return clouds, viewpoints


@pytest.fixture(scope="module")
def merged(site):
    clouds, viewpoints = site
    return merge_clouds(clouds, CloudConfig(), viewpoints)


def test_frames_of_one_surface_agree_where_they_overlap(site):
    clouds, _ = site
    for i, cloud in enumerate(clouds):
        others = SiteCloud.concatenate([c for j, c in enumerate(clouds) if j != i])
        distance, _ = cKDTree(others.xyz).query(cloud.xyz)
        overlap = distance < 0.05
        assert overlap.mean() > 0.2, overlap.mean()
        assert np.median(distance[overlap]) < 0.01, np.median(distance[overlap])


def test_merged_points_keep_one_a_voxel_and_the_grid_spacing(site, merged):
    clouds, _ = site
    voxel = CloudConfig().voxel_m
    assert 0 < len(merged) < sum(map(len, clouds))
    cells = np.floor(merged.xyz / voxel).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == len(merged)
    spacing, _ = cKDTree(merged.xyz).query(merged.xyz, k=2)
    # neighbouring voxels' means can sit close across their shared face, but seldom
    assert np.quantile(spacing[:, 1], 0.05) > voxel / 2 * 0.8


def test_merged_normals_are_unit_and_face_up_on_this_terrain(merged):
    assert merged.normals is not None and merged.normals.shape == merged.xyz.shape
    assert np.allclose(np.linalg.norm(merged.normals, axis=1), 1.0, atol=1e-5)
    assert np.median(merged.normals[:, 2]) > 0.95
    assert (merged.normals[:, 2] > 0.7).mean() > 0.9


def test_normals_face_up_without_viewpoints(site):
    clouds, _ = site
    assert (merge_clouds(clouds).normals[:, 2] >= 0).all()


def test_points_floating_above_the_ground_are_removed(site):
    clouds, viewpoints = site
    rng = np.random.default_rng(3)
    ground = clouds[0].select(rng.choice(len(clouds[0]), 200, replace=False))
    floating = SiteCloud(
        ground.xyz + [0.0, 0.0, 0.5], ground.intensity, ground.frame, ground.source, ground.error_m
    )
    merged = merge_clouds([*clouds, floating], CloudConfig(), viewpoints)
    distance, _ = cKDTree(merged.xyz).query(floating.xyz)
    assert (distance > 1e-3).all(), (distance <= 1e-3).sum()


def test_a_sure_point_outweighs_an_unsure_one_in_its_voxel():
    cloud = SiteCloud(
        xyz=[[0.001, 0.001, 0.001], [0.009, 0.009, 0.009]],
        intensity=[0.2, 0.8],
        frame=[3, 5],
        source=[STEREO, MONO],
        error_m=[0.002, 0.05],
    )
    merged = voxel_merge(cloud, 0.01)
    assert len(merged) == 1
    assert np.linalg.norm(merged.xyz[0] - 0.001) < 0.0001  # a plain mean would be at 0.005
    assert merged.frame[0] == 3 and merged.source[0] == STEREO
    assert merged.error_m[0] == pytest.approx((1 / 0.002**2 + 1 / 0.05**2) ** -0.5, rel=1e-6)
    assert merged.intensity[0] == pytest.approx(0.2, abs=0.002)


def test_points_without_an_image_leave_a_voxel_the_intensity_it_has():
    cloud = SiteCloud(
        xyz=[[0.001, 0.001, 0.001], [0.002, 0.002, 0.002], [0.5, 0.5, 0.5]],
        intensity=[0.4, np.nan, np.nan],
        frame=[0, 1, 1],
        source=[STEREO] * 3,
        error_m=[0.01, 0.001, 0.001],
    )
    merged = voxel_merge(cloud, 0.01)
    assert merged.intensity[0] == pytest.approx(0.4) and np.isnan(merged.intensity[1])


def test_a_cloud_comes_back_from_its_ply_to_float32_precision(merged, tmp_path):
    path = tmp_path / "cloud.ply"
    write_cloud_ply(path, merged)
    header = path.read_bytes().split(b"end_header", 1)[0].decode("ascii")
    assert "format binary_little_endian 1.0" in header
    for line in (
        "property float x",
        "property float y",
        "property float z",
        "property float nx",
        "property float intensity",
        "property int frame",
        "property uchar source",
        "property float error_m",
    ):
        assert line in header, line
    for back in (read_cloud_ply(path), cloud_from_ply_bytes(cloud_to_ply_bytes(merged))):
        assert np.array_equal(back.xyz, merged.xyz.astype(np.float32))
        assert np.array_equal(back.normals, merged.normals)
        assert np.array_equal(back.intensity, merged.intensity, equal_nan=True)
        assert np.array_equal(back.frame, merged.frame)
        assert np.array_equal(back.source, merged.source)
        assert np.array_equal(back.error_m, merged.error_m)


def test_a_mesh_is_written_as_float32_and_read_back_by_open3d(tmp_path):
    import open3d as o3d

    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.1]], float)
    triangles = np.array([[0, 1, 2], [1, 3, 2]], np.int32)
    normals = np.tile([0.0, 0.0, 1.0], (4, 1))
    path = tmp_path / "mesh.ply"
    write_mesh_ply(path, vertices, triangles, normals)
    header = path.read_bytes().split(b"end_header", 1)[0].decode("ascii")
    assert "property float x" in header and "property float nz" in header
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.vertices) == 4 and len(mesh.triangles) == 2
    back_vertices, back_triangles, back_normals = read_mesh_ply(path)
    assert np.array_equal(back_vertices, vertices.astype(np.float32))
    assert np.array_equal(back_triangles, triangles) and np.array_equal(back_normals, normals)
    again = mesh_from_ply_bytes(mesh_to_ply_bytes(vertices, triangles))
    assert np.array_equal(again[1], triangles) and again[2] is None


@pytest.mark.slow
def test_the_mesh_of_a_site_lies_on_its_cloud(merged, tmp_path):
    import open3d as o3d

    vertices, triangles = mesh_cloud(merged, MeshConfig())
    assert vertices.dtype == np.float64 and triangles.dtype == np.int32
    assert len(triangles) > len(merged) / 2
    distance, _ = cKDTree(merged.xyz).query(vertices)
    assert np.median(distance) < 0.02, np.median(distance)
    assert distance.max() <= MeshConfig().max_gap_m + 1e-6  # nothing bridged over the unseen
    lo, hi = merged.xyz.min(axis=0), merged.xyz.max(axis=0)
    assert (vertices >= lo - 1e-9).all() and (vertices <= hi + 1e-9).all()
    path = tmp_path / "site.ply"
    write_mesh_ply(path, vertices, triangles)
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.vertices) == len(vertices) and len(mesh.triangles) == len(triangles)
