"""Stage fuse: each placed site's frames, their fused range maps turned into points along
each pixel's own camera-model ray in the site frame, merged into one cloud and meshed.

Only sites whose placement passed its checks are fused; the others are counted and left
out (the place stage says why). Writes `site_models`: per site the cloud and the mesh as
binary PLY (float32 fields), as the reconstruct command exports them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import pyarrow as pa

from roverpipeline.schemas import SITE_MODELS, ArtifactRef, artifact_key
from roverpipeline.storage import ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.in_flight import InFlight
from roverpipeline.tasks.readers import fused_maps, left_images, pair_rigs, read_poses
from rovervision.fuse import (
    CloudConfig,
    MeshConfig,
    SiteCloud,
    cloud_to_ply_bytes,
    frame_points,
    merge_clouds,
    mesh_cloud,
    mesh_to_ply_bytes,
)
from rovervision.fuse.visibility import View, seen_through

STAGE = "fuse"
STAGE_VERSION = 2  # 2: Poisson on one thread, so a mesh is a function of its cloud
INPUTS = ("poses", "pairs", "enhanced", "depth")


@dataclass(frozen=True)
class FuseConfig:
    """Which pixels become points, and how clouds merge and mesh (all in the key)."""

    stride: int = 2  # every 2nd pixel each way: 1.4 mm apart at 1 m, 1.3 cm at 10 m (1024 px)
    max_range_m: float = 15.0
    # points surer than this (one sigma along the ray) only: stereo beyond about 6 m is
    # coarser, and a cloud meant to the centimetre gains nothing from 10 cm points
    max_error_m: float = 0.05
    free_space_margin_m: float = 0.05  # a point another frame saw this far past is dropped
    cloud: CloudConfig = field(default_factory=CloudConfig)
    mesh: MeshConfig = field(default_factory=MeshConfig)


def key(conf: FuseConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The site models' key: the config and the inputs."""
    return artifact_key("site_models", STAGE_VERSION, asdict(conf), [inputs[n].key for n in INPUTS])


def _result(
    models: ArtifactRef, store: ArtifactStore, *, reused: bool, crashed: int = 0
) -> StageResult:
    table = store.read_table(models, columns=["kind", "count"]).to_pylist()
    clouds = [r["count"] for r in table if r["kind"] == "cloud"]
    counts = {"sites_fused": len(clouds), "cloud_points": int(sum(clouds))}
    if crashed:
        counts["sites_native_crash"] = crashed
    return StageResult({"site_models": models}, counts, reused)


def site_cloud(conf: FuseConfig, order: list[str], poses: dict, rigs: dict, maps, images):
    """The merged cloud of one site's frames (frame numbers are positions in `order`), with
    the points another frame saw through left out; returns it and the frames it holds."""
    clouds, views = [], []
    for frame, pair_id in enumerate(order):
        pose, rig = poses[pair_id]["pose"], rigs.get(pair_id)
        if pose is None or rig is None or pair_id not in maps:
            continue
        camera = pose.camera(rig.left)
        views.append(View(frame, camera, maps[pair_id].range_m))
        points = frame_points(
            maps[pair_id],
            camera,
            images.get(pair_id),
            frame,
            stride=conf.stride,
            max_range_m=conf.max_range_m,
        )
        clouds.append(points.select(points.error_m <= conf.max_error_m))
    if not clouds:
        return None, 0
    cloud = SiteCloud.concatenate(clouds)
    cloud = cloud.select(~seen_through(cloud, views, conf.free_space_margin_m))
    viewpoints = {view.frame: view.camera.center for view in views}
    return merge_clouds([cloud], conf.cloud, viewpoints), len(views)


def run(
    conf: FuseConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """The cloud and mesh of every site placed; returns at once if fused before."""
    input_refs = [inputs[n] for n in INPUTS]
    if store.exists("site_models", output_key):
        return _result(store.ref("site_models", output_key), store, reused=True)
    poses = read_poses(store, inputs["poses"])
    sites: dict[str, list[str]] = {}
    for pair_id, row in poses.items():
        if row["site_ok"]:
            sites.setdefault(row["site_id"], []).append(pair_id)
    rigs = pair_rigs(store, inputs["pairs"])
    flight = InFlight(STAGE, output_key, store, "Open3D")
    with store.writer(
        "site_models",
        SITE_MODELS,
        stage_version=STAGE_VERSION,
        params=asdict(conf),
        inputs=input_refs,
    ) as out:
        for done, (site, order) in enumerate(sorted(sites.items()), start=1):
            if flight.crashed(site):
                continue
            wanted = set(order)
            maps = fused_maps(store, inputs["depth"], wanted)
            images = left_images(store, inputs["enhanced"], wanted)
            with flight.on(site):
                cloud, n_frames = site_cloud(conf, order, poses, rigs, maps, images)
                mesh = mesh_cloud(cloud, conf.mesh) if cloud is not None and len(cloud) else None
            if mesh is not None:
                vertices, triangles = mesh
                rows = [
                    _model_row(site, "cloud", cloud_to_ply_bytes(cloud), len(cloud), n_frames),
                    _model_row(
                        site,
                        "mesh",
                        mesh_to_ply_bytes(vertices, triangles),
                        len(triangles),
                        n_frames,
                    ),
                ]
                out.write(pa.Table.from_pylist(rows, schema=SITE_MODELS.schema))
            if progress:
                progress(done, len(sites))
        out.write(pa.Table.from_pylist([], schema=SITE_MODELS.schema))
        flight.write_skipped()
    flight.clear()
    return _result(out.ref, store, reused=False, crashed=len(flight.skipped))


def _model_row(site: str, kind: str, ply: bytes, count: int, n_frames: int) -> dict:
    return {"site_id": site, "kind": kind, "ply": ply, "count": int(count), "n_frames": n_frames}


stage = Stage(STAGE, FuseConfig, INPUTS, run, key, artifact="site_models")
