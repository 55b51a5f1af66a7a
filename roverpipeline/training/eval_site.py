"""Scoring a reconstructed site against a synthetic drop's truth.

The truth's scene is rebuilt from its options (the renderer is deterministic), so each
fused point's distance to the true surface, and the true height under each DEM cell, come
from the same meshes that rendered the images. The reconstruction's site frame is carried
onto the truth's by the rigid motion that best maps the estimated poses onto the true
ones (`rovervision.place.compare`: both are metric, no scale is fitted), so pose errors
are what is left after it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from roverpipeline.synth.generate import SynthOptions, build_site
from roverpipeline.training.eval_depth import truth_range
from rovervision.camera.io import read_model
from rovervision.fuse import SiteCloud
from rovervision.place import FramePose
from rovervision.place.compare import compare_poses
from rovervision.terrain import Dem, HazardMaps

CLOUD_RANGE_M = 10.0  # points scored: within this of a frame's left camera
COMPLETENESS_RANGE_M = 5.0  # true surface seen within this of a camera ...
COMPLETENESS_TOLERANCE_M = 0.02  # ... covered when a fused point is this near
DEM_RING_M = (1.0, 5.0)  # DEM cells scored: this far (horizontally) from the nearest stop
# ... where the true surface is a height field: cells whose true height varies by more than
# this across the cell's search radius (the lander's walls, rock flanks) are counted apart
DEM_EDGE_RELIEF_M = 0.05
TRUTH_STRIDE = 4  # true range maps are sampled every 4th pixel each way for completeness


@dataclass(frozen=True)
class Truth:
    """What a synthetic drop's truth folder says of one site."""

    index: int
    poses: dict[str, FramePose]  # left product id -> its true pose
    raycaster: o3d.t.geometry.RaycastingScene
    left_model: object  # the rig's left model, rover frame


def load_truth(truth: Path, left_products: list[str]) -> Truth:
    """The truth of the site the given left products were taken at."""
    rows = [r for r in pq.read_table(Path(truth) / "poses.parquet").to_pylist()]
    by_product = {r["left_product"]: r for r in rows}
    known = [by_product[p] for p in left_products if p in by_product]
    if not known:
        raise LookupError(f"{truth}: the truth holds none of the site's frames")
    index = int(np.bincount([r["site"] for r in known]).argmax())
    poses = {
        r["left_product"]: FramePose(
            r["left_product"],
            np.array(r["site_from_rover"], float).reshape(3, 3),
            np.array([r["x"], r["y"], r["z"]]),
        )
        for r in rows
        if r["site"] == index
    }
    options = json.loads((Path(truth) / "options.json").read_text())
    fields = set(SynthOptions.__dataclass_fields__)
    kept = {k: (tuple(v) if isinstance(v, list) else v) for k, v in options.items() if k in fields}
    site = build_site(SynthOptions(**kept), index)
    left = next((Path(truth) / "rig").glob("left.*"))
    return Truth(index, poses, site.scene.raycaster, read_model(left, units="m"))


def cloud_scores(cloud_xyz: np.ndarray, truth: Truth, centres: np.ndarray) -> dict:
    """Distance of each fused point (truth frame) within range to the true surface."""
    near = cKDTree(centres).query(cloud_xyz)[0] <= CLOUD_RANGE_M
    points = o3d.core.Tensor(cloud_xyz[near].astype(np.float32))
    distance = truth.raycaster.compute_distance(points).numpy() if near.any() else np.empty(0)
    return {
        "cloud_to_truth_median_cm": float(np.median(distance) * 100) if len(distance) else None,
        "cloud_to_truth_p95_cm": float(np.percentile(distance, 95) * 100)
        if len(distance)
        else None,
        "n_points_scored": int(near.sum()),
    }


def completeness(cloud_xyz: np.ndarray, truth: Truth, products: list[str], folder: Path) -> float:
    """Share of the true surface seen within 5 m of a camera that a fused point covers."""
    seen = []
    for product in products:
        if product not in truth.poses:
            continue
        camera = truth.poses[product].camera(truth.left_model)
        true = truth_range(folder, product)[::TRUTH_STRIDE, ::TRUTH_STRIDE]
        rows, cols = np.nonzero(np.isfinite(true) & (true <= COMPLETENESS_RANGE_M))
        pixels = np.stack([cols, rows], axis=1) * TRUTH_STRIDE
        origins, directions = camera.unproject(pixels.astype(float))
        seen.append(origins + true[rows, cols][:, None] * directions)
    if not seen or not len(cloud_xyz):
        return 0.0
    surface = np.concatenate(seen)
    gap = cKDTree(cloud_xyz).query(surface, distance_upper_bound=COMPLETENESS_TOLERANCE_M)[0]
    return float(np.isfinite(gap).mean())


def _true_heights(raycaster, xy: np.ndarray, top: float) -> np.ndarray:
    """Height of the first surface met by a vertical ray cast down from `top` at each xy."""
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2], rays[:, 2], rays[:, 5] = xy, top, -1.0
    hit = raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return top - hit


def dem_scores(dem: Dem, alignment, truth: Truth, stops: np.ndarray) -> dict:
    """RMSE (cm) of the measured DEM cells 1-5 m from the nearest stop against the true top
    surface under them (vertical rays cast on the truth's scene); steep cells apart."""
    rows, cols = np.nonzero(np.isfinite(dem.height) & ~dem.filled.astype(bool))
    cell = dem.cell_m
    cells = np.stack([*dem.xy_of(rows, cols), dem.height[rows, cols]], 1)
    ring = cKDTree(stops[:, :2]).query(cells[:, :2])[0]
    inside = (ring >= DEM_RING_M[0]) & (ring <= DEM_RING_M[1])
    rotation, shift = alignment
    moved = cells[inside] @ rotation.T + shift
    top = float(moved[:, 2].max() + 50.0) if len(moved) else 0.0
    offsets = [(dx, dy) for dx in (-cell, 0.0, cell) for dy in (-cell, 0.0, cell)]
    around = np.stack(
        [_true_heights(truth.raycaster, moved[:, :2] + o, top) for o in offsets], axis=1
    )
    centre = around[:, offsets.index((0.0, 0.0))]
    steady = np.isfinite(around).all(axis=1)
    steady[steady] = np.ptp(around[steady], axis=1) <= DEM_EDGE_RELIEF_M
    gap = moved[steady, 2] - centre[steady]
    return {
        "dem_rmse_cm": float(np.sqrt(np.mean(gap**2)) * 100) if len(gap) else None,
        "dem_median_abs_cm": float(np.median(np.abs(gap)) * 100) if len(gap) else None,
        "dem_cells_scored": len(gap),
        "dem_edge_cells": int(inside.sum() - steady.sum()),
    }


def evaluate_site(
    cloud: SiteCloud,
    terrain: tuple[Dem, HazardMaps] | None,
    poses: dict[str, dict],
    order: list[str],
    truth_folder: Path,
) -> dict:
    """Every figure of one site. `terrain`: its DEM and hazard maps (None: not mapped);
    `poses`: pair_id -> poses row with `pose`; `order`: the site's pair ids."""
    placed = [pid for pid in order if poses[pid]["pose"] is not None]
    products = [poses[pid]["left_product_id"] for pid in placed]
    truth = load_truth(truth_folder, products)
    estimated = {p: poses[pid]["pose"] for pid, p in zip(placed, products)}
    reference = {p: truth.poses[p] for p in products}
    left_center = truth.left_model.center
    compared = compare_poses(estimated, reference, camera_offset=left_center)
    alignment = (compared.rotation, compared.translation)
    true_centres = np.array([r.to_site(left_center[None])[0] for r in reference.values()])
    xyz = cloud.xyz @ compared.rotation.T + compared.translation
    stops = np.array([p.position for p in estimated.values()])
    share = compared.max_centre_error_share
    figures = {
        "n_frames": len(placed),
        "pose_center_error_mm": compared.max_centre_error_mm,
        "pose_center_error_median_mm": float(np.median(compared.centre_errors_mm)),
        "pose_center_error_path_percent": None if np.isnan(share) else share * 100,
        "pose_rotation_error_deg": compared.max_rotation_error_deg,
        "pose_scale": None if np.isnan(compared.scale) else compared.scale,
        "path_m": compared.path_length_m,
        **cloud_scores(xyz, truth, true_centres),
        "completeness": completeness(xyz, truth, products, truth_folder),
        "dem_rmse_cm": None,
    }
    if terrain is not None:
        figures |= dem_scores(terrain[0], alignment, truth, stops)
    return figures
