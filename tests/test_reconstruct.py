"""The reconstruction stages on a rendered site: placement (truth and SfM), fusion, terrain and
cross-checks through the store, their keys and reuse, a flagged site, and the commands
`reconstruct` and `eval-site`."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.storage import open_store
from roverpipeline.storage.quarantine import read_quarantine
from roverpipeline.tasks import cross_check, fuse, place, terrain
from roverpipeline.tasks.readers import read_poses, read_site_clouds, read_terrain, site_frames
from roverpipeline.training.eval_site import evaluate_site
from rovervision.fuse import MeshConfig
from rovervision.place.colmap import known_cameras


@pytest.fixture(scope="module")
def drop(site_before_placement):
    return site_before_placement[0]


@pytest.fixture(scope="module")
def staged(site_before_placement):
    """The stages before placement, run once into a store the tests share read-only."""
    _, store, made = site_before_placement
    return store, made


def _downstream(store, made, place_conf):
    """place, fuse, terrain and cross-check on what `made` holds; returns all results."""
    results = {}
    for name, module, conf in (
        ("place", place, place_conf),
        ("fuse", fuse, fuse.FuseConfig()),
        ("terrain", terrain, terrain.TerrainConfig()),
        ("cross_check", cross_check, cross_check.CrossCheckConfig()),
    ):
        inputs = {n: made[n] for n in module.INPUTS if n in made}
        results[name] = module.stage.execute(conf, inputs, store)
        made = {**made, **results[name].outputs}
    return made, results


def _figures(store, made, truth):
    poses = read_poses(store, made["poses"])
    clouds = read_site_clouds(store, made["site_models"])
    mapped = read_terrain(store, made["terrain"])
    [(site, order)] = site_frames(poses).items()
    return evaluate_site(clouds[site], mapped[site], poses, order, truth)


def test_truth_poses_give_a_cloud_and_dem_on_the_true_surface(drop, staged):
    store, made = staged
    made, results = _downstream(store, dict(made), place.PlaceStageConfig(poses="truth"))
    assert results["place"].counts == {"sites_placed": 1, "sites_flagged": 0, "frames_placed": 3}
    assert results["fuse"].counts["sites_fused"] == 1
    assert results["terrain"].counts == {"sites_mapped": 1}
    figures = _figures(store, made, drop / "truth")
    assert figures["n_frames"] == 3 and figures["pose_center_error_mm"] < 1e-6
    assert figures["cloud_to_truth_median_cm"] < 1.0, figures
    assert figures["cloud_to_truth_p95_cm"] < 5.0, figures
    assert figures["completeness"] > 0.6, figures  # 0.68 at 512 px; 0.92 at 1024
    assert figures["dem_median_abs_cm"] < 1.0 and figures["dem_cells_scored"] > 1000, figures
    cloud = next(iter(read_site_clouds(store, made["site_models"]).values()))
    assert set(np.unique(cloud.frame)) == {0, 1, 2} and (cloud.error_m <= 0.05).all()
    dem, hazards = next(iter(read_terrain(store, made["terrain"]).values()))
    assert np.isfinite(dem.height).any() and np.isfinite(hazards.slope_deg).any()
    assert hazards.traversability.shape == hazards.reasons.shape == dem.height.shape
    checks = store.read_table(made["checks"]).to_pylist()
    names = {c["check"] for c in checks}
    assert {"place_frames_placed", "colmap_vs_cahv_median", "objects_vs_depth"} <= names
    median = [c for c in checks if c["check"] == "colmap_vs_cahv_median"]
    assert all(c["passed"] for c in median), median
    again = _downstream(store, dict(staged[1]), place.PlaceStageConfig(poses="truth"))[1]
    assert all(result.reused for result in again.values())  # every stage found its artifact


def test_the_cross_check_makes_each_rigs_cameras_once_and_checks_alike(staged, monkeypatch):
    store, made = staged
    made = _downstream(store, dict(made), place.PlaceStageConfig(poses="truth"))[0]
    linearized = []

    def counted(rig):
        linearized.append(rig.rig_id)
        return known_cameras(rig)

    monkeypatch.setattr(cross_check, "known_cameras", counted)
    conf = cross_check.CrossCheckConfig(triangulation_p95_px=0.51)  # another key: it runs
    rerun = cross_check.stage.execute(conf, {n: made[n] for n in cross_check.INPUTS}, store)
    assert not rerun.reused and linearized and len(linearized) == len(set(linearized))
    columns = ["pair_id", "check", "value", "passed"]
    before = store.read_table(made["checks"], columns=columns).to_pylist()
    assert store.read_table(rerun.outputs["checks"], columns=columns).to_pylist() == before


def test_a_site_that_fails_placement_is_flagged_and_not_fused(drop, staged, tmp_path):
    store, made = staged
    truth = tmp_path / "truth"
    shutil.copytree(drop / "truth", truth)
    table = pq.read_table(truth / "poses.parquet")
    pq.write_table(table.slice(0, 2), truth / "poses.parquet")  # the truth loses a frame
    made = {**made, "truth": str(truth)}
    made, results = _downstream(store, made, place.PlaceStageConfig(poses="truth"))
    assert results["place"].counts == {"sites_placed": 0, "sites_flagged": 1, "frames_placed": 2}
    poses = read_poses(store, made["poses"])
    assert {r["site_reason"] for r in poses.values()} == {"the truth has no pose for 1 of 3 frames"}
    assert results["fuse"].counts == {"sites_fused": 0, "cloud_points": 0}
    assert results["terrain"].counts == {"sites_mapped": 0}


@pytest.mark.slow
def test_sfm_places_the_frames_where_they_were(drop, staged):
    store, made = staged
    conf = place.PlaceStageConfig(poses="sfm")
    result = place.stage.execute(conf, {n: made[n] for n in place.INPUTS}, store)
    assert result.counts["sites_placed"] == 1, store.read_table(result.outputs["place_checks"])
    made = {**made, **result.outputs}
    poses = read_poses(store, made["poses"])
    [order] = site_frames(poses).values()
    assert all(poses[p]["pose"] is not None and poses[p]["method"] == "sfm" for p in order)
    first = poses[order[0]]["pose"]
    assert np.allclose(first.position, 0) and abs(first.rotation[1, 0]) < 1e-9  # yaw 0
    checks = store.read_table(made["place_checks"]).to_pylist()
    assert checks and all(c["passed"] for c in checks), checks
    assert len(store.read_table(made["site_points"])) > 100
    made, _ = _downstream(store, made, conf)
    figures = _figures(store, made, drop / "truth")
    assert figures["pose_center_error_mm"] < 5.0, figures
    assert figures["pose_rotation_error_deg"] < 0.1, figures
    assert figures["cloud_to_truth_median_cm"] < 1.0, figures
    sfm = [c for c in store.read_table(made["checks"]).to_pylist() if c["check"] == "sfm_vs_cloud"]
    assert len(sfm) == 1 and sfm[0]["passed"], sfm


def test_odometry_places_the_frames_from_their_range_maps(drop, staged):
    store, made = staged
    made, results = _downstream(store, dict(made), place.PlaceStageConfig())
    assert results["place"].counts == {"sites_placed": 1, "sites_flagged": 0, "frames_placed": 3}
    poses = read_poses(store, made["poses"])
    assert {r["method"] for r in poses.values()} == {"odometry"}
    checks = {c["check"]: c for c in store.read_table(made["place_checks"]).to_pylist()}
    assert checks["place_inliers"]["passed"] and checks["place_attitude"]["passed"], checks
    figures = _figures(store, made, drop / "truth")
    assert figures["pose_center_error_mm"] < 10.0, figures
    assert figures["pose_rotation_error_deg"] < 0.2, figures
    assert figures["cloud_to_truth_median_cm"] < 1.0, figures


def test_odometry_stops_at_a_frame_it_cannot_place(drop):
    import cv2

    from rovervision.camera import StereoRig, read_model
    from rovervision.place.odometry import place_by_odometry
    from rovervision.place.sfm import SiteFrame

    rig = StereoRig(
        *(read_model(drop / "truth" / "rig" / f"{s}.cahv", units="m") for s in ("left", "right"))
    )
    lefts = sorted(drop.glob("nav/data/calibrated/*/*_ncl_*.png"))
    images = [cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for p in lefts]
    noise = np.random.default_rng(0).integers(0, 255, images[0].shape, np.uint8)
    frames = [SiteFrame(f"f{i}", im, im, rig) for i, im in enumerate([images[0], noise, images[2]])]
    maps = []
    for path in lefts:
        with np.load(drop / "truth" / "frames" / f"{path.stem}.npz") as truth:
            maps.append((truth["range"], np.full(truth["range"].shape, 0.001, np.float32)))
    placed = place_by_odometry(frames, maps)
    assert list(placed.poses) == ["f0"] and not placed.ok
    assert placed.reason.startswith("registered check failed: 0.333")


def test_frames_of_one_acquisition_share_its_pose(drop):
    """The tiles of one Mars 2020 frame share their time: odometry between them (a few
    columns of overlap) would fail, and their models are in one rover frame already."""
    from datetime import datetime

    import cv2

    from rovervision.camera import StereoRig, read_model
    from rovervision.place.odometry import place_by_odometry
    from rovervision.place.sfm import SiteFrame

    rig = StereoRig(
        *(read_model(drop / "truth" / "rig" / f"{s}.cahv", units="m") for s in ("left", "right"))
    )
    left = cv2.imread(str(min(drop.glob("nav/data/calibrated/*/*_ncl_*.png"))), -1)
    blank = np.zeros_like(left)  # no feature to match: only the shared time places it
    moment = datetime(2024, 4, 4, 1, 39, 4, 533000)
    frames = [SiteFrame("tile01", left, left, rig, taken_at=moment)]
    frames.append(SiteFrame("tile04", blank, blank, rig, taken_at=moment))
    maps = [(np.full(left.shape, np.nan, np.float32),) * 2] * 2
    placed = place_by_odometry(frames, maps)
    assert placed.ok and list(placed.poses) == ["tile01", "tile04"]
    np.testing.assert_array_equal(placed.poses["tile04"].rotation, placed.poses["tile01"].rotation)
    np.testing.assert_array_equal(placed.poses["tile04"].position, placed.poses["tile01"].position)
    later = [frames[0], SiteFrame("later", blank, blank, rig, taken_at=moment.replace(second=9))]
    assert list(place_by_odometry(later, maps).poses) == ["tile01"]


def test_wrong_options_are_refused_before_anything_starts(drop, tmp_path):
    runner = CliRunner()
    store, out = str(tmp_path / "store"), str(tmp_path / "out")
    base = ["reconstruct", str(drop), "--store", store, "--out", out]
    no_truth = runner.invoke(app, [*base, "--poses", "truth"])
    assert no_truth.exit_code == 2 and "--truth" in no_truth.output
    unknown = runner.invoke(app, [*base, "--poses", "lidar"])
    assert unknown.exit_code == 2 and "odometry, sfm or truth" in unknown.output
    not_truth = runner.invoke(app, [*base, "--poses", "truth", "--truth", str(tmp_path)])
    assert not_truth.exit_code == 2 and "poses.parquet" in not_truth.output
    assert not (tmp_path / "store").exists()


@pytest.mark.slow
@pytest.mark.long
def test_reconstruct_and_eval_site_commands(prefect_server, drop, tmp_path):
    store, out, scores = tmp_path / "store", tmp_path / "out", tmp_path / "site.json"
    truth = ["--poses", "truth", "--truth", str(drop / "truth")]
    made = CliRunner().invoke(
        app, ["reconstruct", str(drop), "--store", str(store), "--out", str(out), *truth]
    )
    assert made.exit_code == 0, made.output
    missing = CliRunner().invoke(
        app,
        ["reconstruct", str(drop), "--store", str(store), "--out", str(out), "--site", "x"],
    )
    assert missing.exit_code == 2 and "no site 'x'" in missing.output, missing.output
    scored = CliRunner().invoke(
        app,
        [
            "eval-site",
            "--drop",
            str(drop),
            "--truth",
            str(drop / "truth"),
            "--store",
            str(store),
            "--json",
            str(scores),
            "--poses",
            "truth",
        ],
    )
    assert scored.exit_code == 0, scored.output
    [folder] = [p for p in out.iterdir() if p.is_dir()]
    names = {p.name for p in folder.iterdir()}
    site = folder.name
    expected = {"cloud.ply", "mesh.ply", "cloud-top.png", "cloud-rover.png", "dem.png"}
    expected |= {"hillshade.png", "ortho.png", "hazards.png", "checks.json"}
    expected |= {f"{site}-terrain.tif", f"{site}-classes.tif"}
    assert expected <= names, names
    assert str(folder) in made.output.replace("\n", "")
    summary = json.loads(scores.read_text())
    for name in (
        "pose_center_error_mm",
        "pose_rotation_error_deg",
        "cloud_to_truth_median_cm",
        "cloud_to_truth_p95_cm",
        "completeness",
        "dem_rmse_cm",
        "n_frames",
    ):
        assert summary[name] is not None, name
    assert summary["n_frames"] == 3 and summary["checks"]
    # measured 2026-12-24 on this drop with the truth poses: pose centre 6e-13 mm and rotation
    # 0 deg (float noise: the truth passed through, so held to 1 um and 1e-6 deg), cloud to
    # truth median 0.232 cm and p95 0.969 cm, DEM RMSE 0.638 cm (each held to 1.5x), and
    # completeness 0.708 (its shortfall 0.292 held to 1.5x: at least 0.56)
    margin = 1.5
    assert summary["pose_center_error_mm"] <= 1e-3, summary["pose_center_error_mm"]
    assert summary["pose_rotation_error_deg"] <= 1e-6, summary["pose_rotation_error_deg"]
    assert summary["cloud_to_truth_median_cm"] <= 0.232 * margin, summary
    assert summary["cloud_to_truth_p95_cm"] <= 0.969 * margin, summary
    assert summary["dem_rmse_cm"] <= 0.638 * margin, summary
    assert summary["completeness"] >= 1 - (1 - 0.708) * margin, summary


# place and fuse, the fuse stage's Open3D meshing dying (SIGSEGV) on every site
_CRASHING_FUSE = """
import ctypes, json, sys
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import open_store
from rovervision.fuse import MeshConfig
from roverpipeline.tasks import fuse, place

store = open_store(sys.argv[1])
made = {n: ArtifactRef.from_dict(r) if isinstance(r, dict) else r
        for n, r in json.loads(sys.argv[2]).items()}
made |= place.stage.execute(place.PlaceStageConfig(poses="truth"),
                            {n: made[n] for n in place.INPUTS if n in made}, store).outputs
fuse.mesh_cloud = lambda cloud, conf: ctypes.string_at(0)
fuse.stage.execute(fuse.FuseConfig(mesh=MeshConfig(depth=8)), {n: made[n] for n in fuse.INPUTS},
                   store)
"""
# a mesh depth no other test fuses with: the shared store holds no such artifact yet


def test_a_site_the_fuse_stage_died_on_is_quarantined_by_the_next_run(
    staged, tmp_path, monkeypatch
):
    """Open3D dying on a site ends the run; the next fuse leaves that site out with a
    quarantine row naming it, and the stage commits."""
    store, made = staged
    local = tmp_path / "store"
    shutil.copytree(store.root, local)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    refs = json.dumps({n: r.to_dict() if hasattr(r, "to_dict") else r for n, r in made.items()})
    command = [sys.executable, "-c", _CRASHING_FUSE, str(local), refs]
    died = subprocess.run(command, capture_output=True, check=False)
    assert died.returncode == -signal.SIGSEGV, died.stderr.decode()[-2000:]
    store = open_store(str(local))
    conf = place.PlaceStageConfig(poses="truth")
    placed = place.stage.execute(conf, {n: made[n] for n in place.INPUTS if n in made}, store)
    assert placed.reused  # the crashed run committed its placement
    made = {**made, **placed.outputs}
    conf = fuse.FuseConfig(mesh=MeshConfig(depth=8))
    fused = fuse.stage.execute(conf, {n: made[n] for n in fuse.INPUTS}, store)
    assert fused.counts == {"sites_fused": 0, "cloud_points": 0, "sites_native_crash": 1}
    [site] = site_frames(read_poses(store, made["poses"]))
    (row,) = read_quarantine(store).to_pylist()
    assert (row["item"], row["stage"], row["code"]) == (site, "fuse", "native_crash")
