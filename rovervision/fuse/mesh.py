"""A site's surface mesh from its merged cloud (screened Poisson, trimmed for open terrain)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rovervision.fuse.points import SiteCloud


@dataclass(frozen=True)
class MeshConfig:
    """Poisson reconstruction and the trimming that keeps it to the observed ground."""

    # octree depth: each level about triples the vertices and the time
    # (benchmarks/reconstruct.py times the fuse stage)
    depth: int = 9
    density_quantile: float = 0.05  # vertices of the lowest densities go: surface no point holds
    # vertices farther than this from every point go: Poisson bridging occlusion shadows
    max_gap_m: float = 0.03


def mesh_cloud(cloud: SiteCloud, conf: MeshConfig = MeshConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) float64 and triangles (T, 3) int32 of the cloud's surface.

    Poisson closes the surface around the data; on open terrain the closing part is where the
    vertex density is lowest, outside the cloud's bounds, and far from every point (the
    ground hidden behind rocks), so all three are cut away.
    """
    # open3d is imported here only: the core rovervision package must import without it
    import open3d as o3d

    if cloud.normals is None:
        raise ValueError("Poisson reconstruction needs the cloud's normals (merge_clouds)")
    points = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.xyz))
    points.normals = o3d.utility.Vector3dVector(cloud.normals.astype(np.float64))
    # one thread, for the same mesh from the same cloud (issue 37): threaded, the vertices
    # come out in a different order each call and some move by up to 40 um (sums taken in
    # another order), so the density and gap cuts keep a few other vertices.
    # o3d.utility.set_max_threads(1) does not settle it. On the 2 shared cores one thread took
    # 0.93-1.15 times as long as all (58k points, depth 9)
    mesh, densities = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
        points, depth=conf.depth, n_threads=1
    )
    densities = np.asarray(densities)
    mesh.remove_vertices_by_mask(densities < np.quantile(densities, conf.density_quantile))
    mesh = mesh.crop(points.get_axis_aligned_bounding_box())
    vertices = o3d.geometry.PointCloud(mesh.vertices)
    gap = np.asarray(vertices.compute_point_cloud_distance(points))
    mesh.remove_vertices_by_mask(gap > conf.max_gap_m)
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles, np.int32)
