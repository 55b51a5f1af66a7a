"""The files `rover-vision reconstruct` writes for each site, from the store's artifacts:
the cloud and mesh (PLY), the terrain and hazard layers (GeoTIFF), and pictures (PNG)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2

from schemas import ArtifactRef
from storage import open_store


def _write_png(path: Path, image) -> Path:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"{path}: could not write the image")
    return path


def write_site_files(store: str, result: dict, out: Path) -> dict[str, list[Path]]:
    """Every site's files under `out`/<site id>/; returns them per site."""
    from rovervision.fuse import cloud_from_ply_bytes
    from rovervision.fuse.views import camera_view, top_view
    from rovervision.terrain import (
        hazard_png,
        height_png,
        height_sigma_png,
        hillshade_png,
        ortho_png,
        write_site_terrain,
    )
    from tasks.place import read_poses
    from tasks.stage_inputs import pair_rigs
    from tasks.terrain import read_terrain

    opened = open_store(store)
    poses = read_poses(opened, ArtifactRef.from_dict(result["poses"]))
    rigs = pair_rigs(opened, ArtifactRef.from_dict(result["pairs"]))
    terrain = read_terrain(opened, ArtifactRef.from_dict(result["terrain"]))
    checks = opened.read_table(ArtifactRef.from_dict(result["checks"])).to_pylist()
    written: dict[str, list[Path]] = {}
    for row in opened.read_table(ArtifactRef.from_dict(result["site_models"])).to_pylist():
        site = row["site_id"]
        folder = out / site
        folder.mkdir(parents=True, exist_ok=True)
        files = written.setdefault(site, [])
        path = folder / f"{row['kind']}.ply"
        path.write_bytes(row["ply"])
        files.append(path)
        if row["kind"] != "cloud":
            continue
        cloud = cloud_from_ply_bytes(row["ply"])
        files.append(_write_png(folder / "cloud-top.png", top_view(cloud)))
        first = next(
            (p for p, r in poses.items() if r["site_id"] == site and r["pose"] is not None), None
        )
        if first is not None and rigs.get(first) is not None:
            camera = poses[first]["pose"].camera(rigs[first].left)
            files.append(_write_png(folder / "cloud-rover.png", camera_view(cloud, camera)))
    for site, (dem, hazards) in terrain.items():
        folder = out / site
        folder.mkdir(parents=True, exist_ok=True)
        files = written.setdefault(site, [])
        files += write_site_terrain(folder, site, dem, hazards)
        files.append(height_png(dem, folder / "dem.png"))
        files.append(height_sigma_png(dem, folder / "dem-sigma.png"))
        files.append(hillshade_png(dem, folder / "hillshade.png"))
        files.append(ortho_png(dem, folder / "ortho.png"))
        files.append(hazard_png(hazards, dem, folder / "hazards.png"))
    for site, files in written.items():
        path = out / site / "checks.json"
        rows = [c for c in checks if c["site_id"] == site]
        path.write_text(json.dumps(rows, indent=2) + "\n")
        files.append(path)
    return written
