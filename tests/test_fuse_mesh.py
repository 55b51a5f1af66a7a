"""A site's mesh is a function of its cloud: two runs from scratch, in one process or two, must
store the same bytes (issue 37). Threaded, Poisson gave a different mesh nearly every call,
even on this small cloud."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from rovervision.fuse import MeshConfig, SiteCloud, mesh_cloud, mesh_to_ply_bytes

CONF = MeshConfig(depth=6)

# meshes the cloud saved in argv[1] and writes its PLY bytes to argv[2]
MESH_IN_A_NEW_PROCESS = """
import sys
from pathlib import Path

import numpy as np

from rovervision.fuse import MeshConfig, SiteCloud, mesh_cloud, mesh_to_ply_bytes

with np.load(sys.argv[1]) as saved:
    cloud = SiteCloud(**saved)
Path(sys.argv[2]).write_bytes(mesh_to_ply_bytes(*mesh_cloud(cloud, MeshConfig(depth=6))))
"""


@pytest.fixture(scope="module")
def cloud() -> SiteCloud:
    """5000 points of a 2 m patch of gently rolling ground, with its true normals."""
    rng = np.random.default_rng(37)
    x, y = rng.uniform(-1.0, 1.0, (2, 5000))
    z = 0.05 * np.sin(3 * x) * np.cos(2 * y) + 0.002 * rng.standard_normal(x.shape)
    normals = np.c_[-0.15 * np.cos(3 * x) * np.cos(2 * y), 0.1 * np.sin(3 * x) * np.sin(2 * y)]
    normals = np.c_[normals, np.ones_like(x)]
    return SiteCloud(
        xyz=np.c_[x, y, z],
        intensity=np.full(x.shape, np.nan),
        frame=np.zeros(x.shape),
        source=np.zeros(x.shape),
        error_m=np.full(x.shape, 0.002),
        normals=normals / np.linalg.norm(normals, axis=1, keepdims=True),
    )


def test_meshing_one_cloud_twice_gives_the_same_mesh(cloud):
    first, second = mesh_cloud(cloud, CONF), mesh_cloud(cloud, CONF)
    assert len(first[1]) > 1000
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])


def test_another_process_meshes_the_cloud_to_the_same_bytes(cloud, tmp_path):
    saved, ply = tmp_path / "cloud.npz", tmp_path / "mesh.ply"
    fields = ("xyz", "intensity", "frame", "source", "error_m", "normals")
    np.savez(saved, **{name: getattr(cloud, name) for name in fields})
    subprocess.run([sys.executable, "-c", MESH_IN_A_NEW_PROCESS, str(saved), str(ply)], check=True)
    assert ply.read_bytes() == mesh_to_ply_bytes(*mesh_cloud(cloud, CONF))
