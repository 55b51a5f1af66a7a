"""Stage export: every reconstructed site's files where its users open them, under `out` (a
folder or an s3:// prefix), one folder per site: the cloud and the mesh (PLY, the bytes the
fuse stage stored), the terrain and class layers (GeoTIFF), pictures (PNG) and the site's
checks (JSON).

The files lie outside the store, which cannot tell whether they are still there, so the
stage's task is not cached: each run renders every file and writes only those whose bytes
are not there already (each whole, as the store writes its own files: a temporary sibling
renamed, or one upload), so a second run into the same place writes nothing and a deleted
file comes back. Writes `exports`: each file with its path, size and sha256, which the
reconstruct command prints.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import pyarrow as pa

from roverpipeline.schemas import EXPORTS, ArtifactRef, artifact_key
from roverpipeline.storage import ArtifactStore, open_store
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.readers import (
    pair_rigs,
    read_poses,
    read_terrain,
    rover_camera,
    site_frames,
)
from rovervision.camera.models import CameraModel
from rovervision.fuse import cloud_from_ply_bytes
from rovervision.fuse.views import camera_view, top_view
from rovervision.terrain import (
    Dem,
    HazardMaps,
    hazard_image,
    height_image,
    height_sigma_image,
    hillshade_image,
    ortho_image,
    site_geotiffs,
)

STAGE = "export"
STAGE_VERSION = 1
ARTIFACTS = ("site_models", "poses", "pairs", "terrain", "checks")
INPUTS = (*ARTIFACTS, "out")


@dataclass(frozen=True)
class ExportConfig:
    """The names of a site's files in its folder, `out`/<site id>/, where `{site}` stands for
    the site id (all in the key)."""

    cloud: str = "cloud.ply"
    mesh: str = "mesh.ply"
    cloud_top: str = "cloud-top.png"
    cloud_rover: str = "cloud-rover.png"
    terrain: str = "{site}-terrain.tif"
    classes: str = "{site}-classes.tif"
    dem: str = "dem.png"
    dem_sigma: str = "dem-sigma.png"
    hillshade: str = "hillshade.png"
    ortho: str = "ortho.png"
    hazards: str = "hazards.png"
    checks: str = "checks.json"


def _params(conf: ExportConfig, where: str) -> dict:
    """The names and where they go (`out` as the store opens it: a folder by its absolute
    path), as the key takes them."""
    return {**asdict(conf), "out": where}


def key(conf: ExportConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The exports' key: the names, `out`, and the artifacts the files are made from."""
    params = _params(conf, open_store(inputs["out"]).uri)
    return artifact_key("exports", STAGE_VERSION, params, [inputs[n].key for n in ARTIFACTS])


def _png(image: np.ndarray) -> bytes:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"an image of shape {image.shape} did not encode as PNG")
    return encoded.tobytes()


def site_files(
    conf: ExportConfig,
    site: str,
    models: dict[str, bytes],
    camera: CameraModel | None,
    terrain: tuple[Dem, HazardMaps] | None,
    checks: list[dict],
) -> Iterator[tuple[str, bytes]]:
    """The names and bytes of one site's files, made one at a time: its PLY files (`models`,
    by kind), the cloud from above and through `camera`, the GeoTIFFs and pictures of its
    terrain, and its checks."""
    for kind, name in (("cloud", conf.cloud), ("mesh", conf.mesh)):
        if kind in models:
            yield name, models[kind]
    if "cloud" in models:
        cloud = cloud_from_ply_bytes(models["cloud"])
        yield conf.cloud_top, _png(top_view(cloud))
        if camera is not None:
            yield conf.cloud_rover, _png(camera_view(cloud, camera))
    if terrain is not None:
        dem, hazards = terrain
        measured, classes = site_geotiffs(site, dem, hazards)
        yield conf.terrain.format(site=site), measured
        yield conf.classes.format(site=site), classes
        yield conf.dem, _png(height_image(dem))
        yield conf.dem_sigma, _png(height_sigma_image(dem))
        yield conf.hillshade, _png(hillshade_image(dem))
        yield conf.ortho, _png(ortho_image(dem))
        yield conf.hazards, _png(hazard_image(hazards, dem))
    yield conf.checks, (json.dumps(checks, indent=2) + "\n").encode()


def _deliver(target: ArtifactStore, site: str, name: str, data: bytes) -> tuple[dict, bool]:
    """Write `data` as `name` in the site's folder unless the same bytes are there; its row
    of `exports`, and whether it wrote."""
    path = f"{site}/{name}"
    wrote = target.put_bytes_if_changed(path, data)
    digest = hashlib.sha256(data).hexdigest()
    row = {"site_id": site, "name": name, "path": target.describe(path), "bytes": len(data)}
    return {**row, "sha256": digest}, wrote


def _site_models(store: ArtifactStore, models: ArtifactRef) -> dict[str, dict[str, bytes]]:
    """site_id -> kind ("cloud", "mesh") -> its PLY bytes."""
    by_site: dict[str, dict[str, bytes]] = {}
    for row in store.read_table(models, columns=["site_id", "kind", "ply"]).to_pylist():
        by_site.setdefault(row["site_id"], {})[row["kind"]] = row["ply"]
    return by_site


def run(
    conf: ExportConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """Every fused or mapped site's files into `out`, each written only where it differs."""
    target = open_store(inputs["out"])  # a folder or prefix written as the store writes files
    poses = read_poses(store, inputs["poses"])
    rigs = pair_rigs(store, inputs["pairs"])
    terrain = read_terrain(store, inputs["terrain"])
    checks = store.read_table(inputs["checks"]).to_pylist()
    models = _site_models(store, inputs["site_models"])
    frames = site_frames(poses)
    sites = sorted(models.keys() | terrain.keys())
    rows, written = [], 0
    for done, site in enumerate(sites, start=1):
        camera = rover_camera(frames[site], poses, rigs)
        own = [c for c in checks if c["site_id"] == site]
        for name, data in site_files(
            conf, site, models.get(site, {}), camera, terrain.get(site), own
        ):
            row, wrote = _deliver(target, site, name, data)
            rows.append(row)
            written += wrote
        if progress:
            progress(done, len(sites))
    refs = [inputs[n] for n in ARTIFACTS]
    with store.writer(
        "exports",
        EXPORTS,
        stage_version=STAGE_VERSION,
        params=_params(conf, target.uri),
        inputs=refs,
    ) as out:
        reused = out.committed and not written
        out.write(pa.Table.from_pylist(rows, schema=EXPORTS.schema))
    counts = {"files_written": written, "files_unchanged": len(rows) - written}
    return StageResult({"exports": out.ref}, counts, reused)


stage = Stage(STAGE, ExportConfig, INPUTS, run, key, artifact="exports", cached=False)
