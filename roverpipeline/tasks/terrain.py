"""Stage terrain: each fused site's cloud gridded into a DEM (with its height sigma, count,
spread and orthoimage) and the hazard layers for a Pragyan-size rover with their bands, all on
one north-up grid.

Points are weighted by the inverse variance of their error band, so a stereo point outweighs
a monocular one in the same cell; each band, along the point's ray, is first projected onto
the height of the ground (`vertical_band`), its ray running from the camera centre of the
frame that saw it, which the poses and the pairs' rigs give. Writes `terrain`: one row per
site and layer, raw arrays with the grid's origin and cell; the reconstruct command writes
them out as GeoTIFF and PNG.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import pyarrow as pa

from roverpipeline.schemas import TERRAIN, ArtifactRef, artifact_key
from roverpipeline.storage import ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.readers import (
    BAND_LAYERS,
    DEM_LAYERS,
    HAZARD_LAYERS,
    pair_rigs,
    read_poses,
    read_site_clouds,
    site_frames,
)
from rovervision.fuse import SiteCloud
from rovervision.terrain import (
    Dem,
    DemConfig,
    HazardConfig,
    HazardMaps,
    grid_dem,
    hazard_maps,
    vertical_band,
)

STAGE = "terrain"
# 2: a height sigma, bands of the hazard measures and verdicts that heed them; the poses and
# pairs as inputs, for the points' rays
STAGE_VERSION = 3  # 3: step and roughness measured on wheel-averaged heights (hazards.py)
INPUTS = ("site_models", "poses", "pairs")
MIN_ERROR_M = 0.001  # bands below a millimetre weigh as a millimetre


@dataclass(frozen=True)
class TerrainConfig:
    """The grid and the hazard thresholds (all in the key)."""

    dem: DemConfig = field(default_factory=DemConfig)
    hazards: HazardConfig = field(default_factory=HazardConfig)


def key(conf: TerrainConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The terrain key: the config, the site models and the poses and rigs their rays need."""
    return artifact_key("terrain", STAGE_VERSION, asdict(conf), [inputs[n].key for n in INPUTS])


def camera_centres(order: list[str], poses: dict, rigs: dict) -> np.ndarray:
    """The left camera centre (F, 3) of each of a site's frames, numbered by their place in
    `order` as the fuse stage numbers them; NaN for a frame without a pose or a rig."""
    centres = np.full((len(order), 3), np.nan)
    for frame, pair_id in enumerate(order):
        pose, rig = poses[pair_id]["pose"], rigs.get(pair_id)
        if pose is not None and rig is not None:
            centres[frame] = pose.camera(rig.left).center
    return centres


def site_terrain(
    cloud: SiteCloud, centres: np.ndarray, conf: TerrainConfig
) -> tuple[Dem, HazardMaps]:
    """A site's DEM and hazard maps from its fused cloud (with normals, as the fuse stage
    makes it) and its frames' camera centres; a point with no band or no ray weighs as 1 m."""
    band = vertical_band(cloud.xyz, cloud.error_m, centres[cloud.frame], cloud.normals)
    error = np.maximum(np.nan_to_num(band, nan=1.0), MIN_ERROR_M)
    dem = grid_dem(cloud.xyz, cloud.intensity, conf.dem, error_m=error)
    return dem, hazard_maps(dem, conf.hazards)


def _layer_rows(site: str, dem: Dem, hazards: HazardMaps) -> list[dict]:
    layers = {name: getattr(dem, name) for name in DEM_LAYERS}
    layers |= {name: getattr(hazards, name) for name in (*HAZARD_LAYERS, *BAND_LAYERS)}
    rows = []
    for name, array in layers.items():
        array = np.ascontiguousarray(array)
        dtype = array.dtype.newbyteorder("<")
        rows.append(
            {
                "site_id": site,
                "layer": name,
                "dtype": dtype.str,
                "rows": array.shape[0],
                "cols": array.shape[1],
                "x0": float(dem.x0),
                "y0": float(dem.y0),
                "cell_m": float(dem.cell_m),
                "data": array.astype(dtype).tobytes(),
            }
        )
    return rows


def _result(terrain: ArtifactRef, store: ArtifactStore, *, reused: bool) -> StageResult:
    sites = set(store.read_table(terrain, columns=["site_id"]).column("site_id").to_pylist())
    return StageResult({"terrain": terrain}, {"sites_mapped": len(sites)}, reused)


def run(
    conf: TerrainConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """The terrain layers of every fused site; returns at once if made before."""
    input_refs = [inputs[n] for n in INPUTS]
    if store.exists("terrain", output_key):
        return _result(store.ref("terrain", output_key), store, reused=True)
    clouds = read_site_clouds(store, inputs["site_models"])
    poses = read_poses(store, inputs["poses"])
    rigs = pair_rigs(store, inputs["pairs"])
    frames = site_frames(poses)
    with store.writer(
        "terrain", TERRAIN, stage_version=STAGE_VERSION, params=asdict(conf), inputs=input_refs
    ) as out:
        for done, (site, cloud) in enumerate(sorted(clouds.items()), start=1):
            dem, hazards = site_terrain(cloud, camera_centres(frames[site], poses, rigs), conf)
            out.write(pa.Table.from_pylist(_layer_rows(site, dem, hazards), schema=TERRAIN.schema))
            if progress:
                progress(done, len(clouds))
        out.write(pa.Table.from_pylist([], schema=TERRAIN.schema))
    return _result(out.ref, store, reused=False)


stage = Stage(STAGE, TerrainConfig, INPUTS, run, key, artifact="terrain")
