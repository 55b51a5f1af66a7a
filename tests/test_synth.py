"""The synthetic archive: layout file by file, determinism, and the truth against geometry."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import cv2
import defusedxml.ElementTree as SafeET
import numpy as np
import pds4_tools
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.synth.generate import SynthOptions, build_site, generate
from roverpipeline.synth.objects import CLASSES
from rovervision.camera import CAHVORE, StereoRig, read_model, triangulate

PRODUCT = re.compile(r"^ch3_nav_(ncl|ncr)_(\d{8})T\d{10}_d_img_(d32|gnh|kru|nno|bl1)_\d{3}$")
OPTIONS = SynthOptions(
    sites=2,
    frames=2,
    seed=11,
    size=(320, 320),
    lander_probability=1.0,
    track_probability=1.0,
    val_fraction=0.5,
    test_fraction=0.0,
    preview=True,
)


@pytest.fixture(scope="module")
def drop(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("drop")
    generate(root, OPTIONS)
    return root


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def products(drop: Path) -> list[Path]:
    return sorted((drop / "nav" / "data" / "calibrated").glob("*/*.png"))


def test_drop_layout_file_by_file(drop):
    nav = drop / "nav"
    assert (nav / "bundle.xml").is_file()
    assert sorted(p.name for p in (nav / "calibration").iterdir()) == [
        "ch3_nav_left_cahv.txt",
        "ch3_nav_left_cahv.xml",
        "ch3_nav_right_cahv.txt",
        "ch3_nav_right_cahv.xml",
        "collection_calibration_inventory.csv",
    ]
    pngs = products(drop)
    assert len(pngs) == 2 * OPTIONS.sites * OPTIONS.frames
    for png in pngs:
        match = PRODUCT.match(png.stem)
        assert match, png.name
        assert png.parent.name == match.group(2)  # data/calibrated/YYYYMMDD/
        assert png.with_suffix(".xml").is_file()
        image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert image.dtype == np.uint8 and image.shape == (320, 320)
    expected = {p.relative_to(nav) for p in pngs} | {
        p.with_suffix(".xml").relative_to(nav) for p in pngs
    }
    found = {p.relative_to(nav) for p in (nav / "data").rglob("*") if p.is_file()}
    assert found - expected == {Path("data/calibrated/collection_data_calibrated_inventory.csv")}
    # the truth is beside the drop, never inside it
    assert not any("truth" in str(p) or p.suffix in (".npz", ".parquet") for p in nav.rglob("*"))


def test_labels_parse_and_describe_their_png(drop):
    for png in products(drop)[:3]:
        label = png.with_suffix(".xml")
        structures = pds4_tools.read(str(label), lazy_load=True, quiet=True)
        meta = structures[0].meta_data
        assert meta["Axis_Array"][0]["elements"] == 320 and meta["Axis_Array"][1]["elements"] == 320
        root = SafeET.parse(label).getroot()
        tags = [element.tag.split("}")[-1].lower() for element in root.iter()]
        forbidden = ("cahv", "camera_model", "quaternion", "model_transform")
        assert not [t for t in tags if "pose" in t.split("_") or any(f in t for f in forbidden)]
        lid = root.find("{*}Identification_Area/{*}logical_identifier").text
        assert lid == f"urn:isro:isda:ch3_chr.nav:data_calibrated:{png.stem.lower()}"


def test_calibration_holds_the_real_rig(drop):
    left = read_model(drop / "nav" / "calibration" / "ch3_nav_left_cahv.txt", units="mm")
    right = read_model(drop / "nav" / "calibration" / "ch3_nav_right_cahv.txt", units="mm")
    assert StereoRig(left, right).baseline == pytest.approx(0.24206, abs=5e-6)


@pytest.mark.slow
@pytest.mark.long
def test_same_seed_same_bytes(tmp_path):
    options = SynthOptions(sites=1, frames=1, seed=4, size=(192, 160))
    generate(tmp_path / "a", options)
    generate(tmp_path / "b", options)
    first, second = tree_digest(tmp_path / "a"), tree_digest(tmp_path / "b")
    assert first == second and len(first) > 15
    generate(tmp_path / "c", SynthOptions(sites=1, frames=1, seed=5, size=(192, 160)))
    assert tree_digest(tmp_path / "c") != first


def load_pair(drop: Path, index: int):
    poses = pq.read_table(drop / "truth" / "poses.parquet").to_pylist()
    pose = poses[index]
    rig = {
        side: read_model(drop / "truth" / "rig" / f"{side}.cahv", units="m")
        for side in ("left", "right")
    }
    rotation = np.array(pose["site_from_rover"]).reshape(3, 3)
    position = np.array([pose["x"], pose["y"], pose["z"]])
    cameras = {side: model.moved(rotation, position) for side, model in rig.items()}
    maps = {
        side: np.load(drop / "truth" / "frames" / f"{pose[f'{side}_product']}.npz")
        for side in ("left", "right")
    }
    return pose, cameras, maps


def truth_points(camera, maps) -> tuple[np.ndarray, np.ndarray]:
    ranges = maps["range"]
    rows, cols = np.nonzero(np.isfinite(ranges))
    pixels = np.column_stack([cols, rows]).astype(float)
    origins, directions = camera.unproject(pixels)
    return pixels, origins + ranges[rows, cols].astype(np.float64)[:, None] * directions


def test_truth_points_triangulate_back_to_themselves(drop):
    _, cameras, maps = load_pair(drop, 0)
    pixels, points = truth_points(cameras["left"], maps["left"])
    right_px = cameras["right"].project(points)
    xyz, _ = triangulate(cameras["left"], cameras["right"], pixels, right_px)
    assert np.nanmax(np.linalg.norm(xyz - points, axis=1)) < 1e-6
    assert len(points) > 0.5 * 320 * 320  # most of the frame is ground


def test_range_map_is_the_ray_mesh_distance(drop):
    site = build_site(OPTIONS, 0)
    _, cameras, maps = load_pair(drop, 0)
    _, points = truth_points(cameras["left"], maps["left"])
    sample = points[:: max(1, len(points) // 3000)]
    import open3d as o3d

    distance = site.scene.raycaster.compute_distance(
        o3d.core.Tensor(sample.astype(np.float32))
    ).numpy()
    assert np.percentile(distance, 99) < 2e-4  # each point lies on a surface (float32 mesh)
    centre = cameras["left"].center
    directions = (sample - centre) / np.linalg.norm(sample - centre, axis=1, keepdims=True)
    tfar = np.linalg.norm(sample - centre, axis=1) * (1 - 1e-4) - 1e-4
    rays = np.hstack([np.broadcast_to(centre, sample.shape), directions]).astype(np.float32)
    nearer = site.scene.raycaster.test_occlusions(
        o3d.core.Tensor(rays), tnear=0.0, tfar=0.0 + 1e9
    ).numpy()
    assert nearer.all()  # every ray does hit something ...
    hits = site.scene.raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    assert np.all(hits > tfar)  # ... and nothing nearer than the truth range


def test_objects_table_matches_the_maps(drop):
    objects = pq.read_table(drop / "truth" / "objects.parquet").to_pylist()
    poses = pq.read_table(drop / "truth" / "poses.parquet").to_pylist()
    assert {row["class"] for row in objects} <= set(CLASSES)
    assert {"crater", "rock", "artifact"} <= {row["class"] for row in objects}
    for pose in poses[:2]:
        for side in ("left", "right"):
            maps = np.load(drop / "truth" / "frames" / f"{pose[f'{side}_product']}.npz")
            rows = [
                r
                for r in objects
                if r[f"{side}_product"] == pose[f"{side}_product"] and r[f"{side}_visible_px"] > 0
            ]
            assert rows
            for row in rows:
                mask = maps["instance"] == row["instance_id"]
                ys, xs = np.nonzero(mask)
                assert row[f"{side}_visible_px"] == mask.sum()
                assert (
                    row[f"{side}_x0"],
                    row[f"{side}_y0"],
                    row[f"{side}_x1"],
                    row[f"{side}_y1"],
                ) == (xs.min(), ys.min(), xs.max(), ys.max())
                assert row[f"{side}_median_range_m"] == pytest.approx(
                    float(np.median(maps["range"][mask])), rel=1e-6
                )
                assert (
                    0.0 <= row[f"{side}_occlusion"] <= 1.0
                    and 0.0 <= row[f"{side}_truncation"] <= 1.0
                )
                assert row[f"{side}_shadowed"] == pytest.approx(maps["shadow"][mask].mean())
            rotation = np.array(pose["site_from_rover"]).reshape(3, 3)
            position = np.array([pose["x"], pose["y"], pose["z"]])
            row = rows[0]
            site_xyz = np.array(
                [row["centroid_site_x"], row["centroid_site_y"], row["centroid_site_z"]]
            )
            rig_xyz = np.array(
                [row["centroid_rig_x"], row["centroid_rig_y"], row["centroid_rig_z"]]
            )
            np.testing.assert_allclose(rotation @ rig_xyz + position, site_xyz, atol=1e-9)


def test_the_detection_labels_follow_from_the_truth_tables(drop):
    """Each label file is the policy applied to the objects table, the frame's own plain and
    the image the camera took."""
    from roverpipeline.synth.render import ViewTruth
    from roverpipeline.synth.truth import VisibleObject, bowl_contrast, plain_shadow_share
    from roverpipeline.synth.yolo import YoloExample, keep_for_training, label_lines

    objects = sorted(
        pq.read_table(drop / "truth" / "objects.parquet").to_pylist(),
        key=lambda r: r["instance_id"],
    )
    splits = {
        r["site"]: r["split"] for r in pq.read_table(drop / "truth" / "sites.parquet").to_pylist()
    }
    images = {p.stem: p for p in (drop / "nav" / "data").rglob("*.png")}
    plains, by_contrast_alone = [], 0
    for pose in pq.read_table(drop / "truth" / "poses.parquet").to_pylist():
        for side in ("left", "right"):
            product = pose[f"{side}_product"]
            maps = np.load(drop / "truth" / "frames" / f"{product}.npz")
            view = ViewTruth(maps["range"], maps["instance"], maps["normal"], maps["shadow"])
            image = cv2.imread(str(images[product]), cv2.IMREAD_UNCHANGED)
            plains.append(plain_shadow_share(view))
            boxes = []
            for row in objects:
                if row[f"{side}_product"] != product or not row[f"{side}_visible_px"]:
                    continue
                box = tuple(row[f"{side}_{k}"] for k in ("x0", "y0", "x1", "y1"))
                seen = VisibleObject(
                    box,
                    row[f"{side}_visible_px"],
                    row[f"{side}_median_range_m"],
                    row[f"{side}_occlusion"],
                    row[f"{side}_truncation"],
                    row[f"{side}_shadowed"],
                )
                contrast = 0.0
                if row["class"] == "crater":
                    contrast = bowl_contrast(image, view, row["instance_id"], box)
                if keep_for_training(seen, OPTIONS.size, row["class"], plains[-1], contrast):
                    boxes.append((row["class"], box))
                    by_contrast_alone += not keep_for_training(
                        seen, OPTIONS.size, row["class"], plains[-1], 0.0
                    )
            split = splits[pose["site"]]
            expected = label_lines(YoloExample(product, b"", split, tuple(boxes), OPTIONS.size))
            path = drop / "yolo" / "labels" / split / f"{product}.txt"
            assert path.read_text() == expected, path.name
    assert max(plains) > 0  # the frames' plains hold shadow: the rule had something to discount
    assert by_contrast_alone > 0  # some craters are labelled for their walls alone


def test_objects_cut_by_the_frame_edge_are_truncated(drop):
    objects = pq.read_table(drop / "truth" / "objects.parquet").to_pylist()
    at_edge = [
        r
        for r in objects
        if r["left_visible_px"] > 50 and (r["left_x0"] == 0 or r["left_x1"] == 319)
    ]
    inside = [
        r
        for r in objects
        if r["left_visible_px"] > 50
        and 5 < r["left_x0"]
        and r["left_x1"] < 314
        and 5 < r["left_y0"]
        and r["left_y1"] < 314
        and r["class"] == "rock"
    ]
    assert at_edge and inside
    assert max(r["left_truncation"] for r in at_edge) > 0.05
    assert all(r["left_truncation"] == 0.0 for r in inside)


def test_poses_times_and_sites(drop):
    poses = pq.read_table(drop / "truth" / "poses.parquet").to_pylist()
    assert len(poses) == OPTIONS.sites * OPTIONS.frames
    for pose in poses:
        delay = (pose["right_time"] - pose["left_time"]).total_seconds()
        assert 30.0 <= delay <= 43.0
        left = np.array([pose[f"left_center_{a}"] for a in "xyz"])
        right = np.array([pose[f"right_center_{a}"] for a in "xyz"])
        assert np.linalg.norm(left - right) == pytest.approx(0.24206, abs=5e-6)
    sites = pq.read_table(drop / "truth" / "sites.parquet").to_pylist()
    assert [s["split"] for s in sites].count("val") == 1
    assert all(5.0 <= s["sun_elevation_deg"] <= 40.0 for s in sites)
    assert all(s["lander"] and s["track"] for s in sites)


def test_yolo_export_is_split_by_site(drop):
    yolo = drop / "yolo"
    data = (yolo / "data.yaml").read_text()
    assert "nc: 3" in data and "0: crater" in data and "1: rock" in data and "2: artifact" in data
    poses = pq.read_table(drop / "truth" / "poses.parquet").to_pylist()
    sites = {
        s["site"]: s["split"] for s in pq.read_table(drop / "truth" / "sites.parquet").to_pylist()
    }
    labelled = 0
    for pose in poses:
        for side in ("left", "right"):
            product = pose[f"{side}_product"]
            split = sites[pose["site"]]
            assert (yolo / "images" / split / f"{product}.png").is_file()
            lines = (yolo / "labels" / split / f"{product}.txt").read_text().splitlines()
            for line in lines:
                cls, *box = line.split()
                assert int(cls) in (0, 1, 2)
                assert all(0.0 < float(v) <= 1.0 for v in box)
            labelled += len(lines)
    assert labelled > 20
    assert (drop / "preview.png").is_file()


def test_cahvore_rig_renders_exact_truth(tmp_path):
    options = SynthOptions(sites=1, frames=1, seed=8, size=(256, 256), rig="cahvore")
    generate(tmp_path, options)
    model = read_model(tmp_path / "nav" / "calibration" / "ch3_nav_left_cahvore.txt", units="mm")
    assert isinstance(model, CAHVORE) and model.image_size == (256, 256)
    poses = pq.read_table(tmp_path / "truth" / "poses.parquet").to_pylist()
    rig = {
        s: read_model(tmp_path / "truth" / "rig" / f"{s}.cahvore", units="m")
        for s in ("left", "right")
    }
    rotation, position = (
        np.array(poses[0]["site_from_rover"]).reshape(3, 3),
        np.array([poses[0][a] for a in "xyz"]),
    )
    cameras = {s: m.moved(rotation, position) for s, m in rig.items()}
    maps = np.load(tmp_path / "truth" / "frames" / f"{poses[0]['left_product']}.npz")
    pixels, points = truth_points(cameras["left"], maps)
    xyz, _ = triangulate(
        cameras["left"], cameras["right"], pixels, cameras["right"].project(points)
    )
    assert np.nanmax(np.linalg.norm(xyz - points, axis=1)) < 1e-6


@pytest.mark.slow
@pytest.mark.long
def test_cli_synth(tmp_path):
    out = tmp_path / "cli"
    result = CliRunner().invoke(
        app, ["synth", "--out", str(out), "--sites", "1", "--frames", "1", "--size", "128", "128"]
    )
    assert result.exit_code == 0, result.output
    assert "wrote 1 stereo pairs" in result.output
    assert len(list((out / "nav" / "data" / "calibrated").glob("*/*.png"))) == 2
    bad = CliRunner().invoke(app, ["synth", "--out", str(out), "--rig", "fisheye9"])
    assert bad.exit_code == 2 and "unknown rig" in bad.output


def test_labels_ask_for_what_a_detector_can_see():
    from roverpipeline.synth.truth import VisibleObject
    from roverpipeline.synth.yolo import keep_for_training

    def seen(
        width: int, height: int, occlusion: float = 0.0, shadowed: float = 0.3
    ) -> VisibleObject:
        box = (100, 100, 99 + width, 99 + height)
        return VisibleObject(box, width * height, 5.0, occlusion, 0, shadowed)

    frame = (1024, 1024)  # 16 px of the frame = 7.5 px at the 480 px input
    # a flat rock: half the side will do
    assert keep_for_training(seen(100, 10), frame, "rock", 0.0, 0.0)
    assert keep_for_training(seen(100, 10), frame, "crater", 0.0, 0.0)  # a dark streak is seen
    # under 3.75 px at the input
    assert not keep_for_training(seen(100, 7), frame, "crater", 0.0, 0.0)
    assert keep_for_training(seen(100, 16), frame, "crater", 0.0, 0.0)
    # no dark pool
    assert not keep_for_training(seen(100, 16, shadowed=0.14), frame, "crater", 0.0, 0.0)
    assert keep_for_training(seen(100, 16, shadowed=0.15), frame, "crater", 0.0, 0.0)
    # a rock needs no shadow, and no contrast
    assert keep_for_training(seen(100, 10, shadowed=0.0), frame, "rock", 0.0, 0.0)
    assert not keep_for_training(seen(12, 12), frame, "rock", 0.0, 0.0)  # too small at the input
    assert not keep_for_training(seen(40, 40, occlusion=0.9), frame, "artifact", 0.0, 0.0)
    # under a sun so low that the grain shadows 20 % of the plain, a bowl 25 % dark is the plain
    assert not keep_for_training(seen(100, 16, shadowed=0.25), frame, "crater", 0.2, 0.0)
    assert not keep_for_training(seen(100, 16, shadowed=0.31), frame, "crater", 0.2, 0.0)  # 0.1375
    assert keep_for_training(seen(100, 16, shadowed=0.33), frame, "crater", 0.2, 0.0)  # 0.1625
    assert keep_for_training(seen(100, 10, shadowed=0.0), frame, "rock", 0.9, 0.0)  # only craters
    # a bowl with no shadow is seen when its walls are lit or shaded unlike the plain
    assert keep_for_training(seen(100, 16, shadowed=0.0), frame, "crater", 0.0, 0.4)
    assert not keep_for_training(seen(100, 16, shadowed=0.0), frame, "crater", 0.0, 0.39)
    assert not keep_for_training(seen(100, 7, shadowed=0.0), frame, "crater", 0.0, 0.9)  # small


def test_a_craters_shadow_counts_beyond_the_plains():
    from roverpipeline.synth.render import ViewTruth
    from roverpipeline.synth.truth import plain_shadow_share
    from roverpipeline.synth.yolo import crater_shadow_excess

    assert crater_shadow_excess(0.3, 0.0) == pytest.approx(0.3)
    assert crater_shadow_excess(0.2, 0.2) == pytest.approx(0.0)
    assert crater_shadow_excess(0.6, 0.2) == pytest.approx(0.5)  # half of what the plain leaves lit
    assert crater_shadow_excess(1.0, 1.0) == 0.0
    # the plain is the ground without objects, sky left out
    rng = np.random.default_rng(1)
    instance = np.zeros((40, 40), np.uint32)
    instance[:10] = 3  # an object, all in shadow
    shadow = np.zeros((40, 40), bool)
    shadow[:10] = True
    shadow[10:20, :10] = True  # 100 of the plain's 800 pixels
    distance = rng.uniform(2, 9, (40, 40)).astype(np.float32)
    distance[30:] = np.nan  # sky: never in shadow, never plain
    view = ViewTruth(distance, instance, np.zeros((40, 40, 3), np.float32), shadow)
    assert plain_shadow_share(view) == pytest.approx(100 / 800)  # rows 10-29 are the plain
    empty = ViewTruth(distance, np.ones((40, 40), np.uint32), view.normal, shadow)
    assert plain_shadow_share(empty) == 0.0  # no plain in sight: nothing to discount


def test_a_bowl_is_seen_by_its_difference_from_the_plain_around_it():
    from roverpipeline.synth.render import ViewTruth
    from roverpipeline.synth.truth import bowl_contrast

    rng = np.random.default_rng(4)
    size = (120, 160)
    image = rng.integers(90, 111, size).astype(np.uint8)  # plain: grain between 90 and 110
    instance = np.zeros(size, np.uint32)
    instance[50:70, 40:100] = 7  # the bowl: 60 x 20 px
    box = (40, 50, 99, 69)
    distance = np.full(size, 5.0, np.float32)
    view = ViewTruth(distance, instance, np.zeros((*size, 3), np.float32), np.zeros(size, bool))
    assert abs(bowl_contrast(image, view, 7, box)) < 0.1  # a dent that looks like the plain
    walls = image.copy()
    walls[50:70, 40:70] = 60  # the wall away from the sun, shaded
    assert bowl_contrast(walls, view, 7, box) == pytest.approx(0.5, abs=0.05)
    walls[50:70, 70:100] = 150  # and the sunlit one
    assert bowl_contrast(walls, view, 7, box) == pytest.approx(1.0)
    # only the bare plain is the reference: a dark rock beside the bowl or black sky below it
    # (not in this frame, but either way) changes nothing
    rock, dark = instance.copy(), walls.copy()
    rock[40:50, 30:110] = 9
    dark[40:50, 30:110] = 0
    sky = distance.copy()
    sky[70:80] = np.nan
    dark[70:80] = 0
    other = ViewTruth(sky, rock, view.normal, view.shadow)
    assert bowl_contrast(dark, other, 7, box) == pytest.approx(1.0)
    assert bowl_contrast(dark, view, 7, box) < 0.9  # counted as plain, they would change it
    # too little plain in sight to compare with, or too little bowl: not seen
    crowded = np.where(instance == 7, 7, 9).astype(np.uint32)
    assert bowl_contrast(walls, ViewTruth(distance, crowded, view.normal, view.shadow), 7, box) == 0
    speck = np.zeros(size, np.uint32)
    speck[60:64, 60:64] = 7  # 16 px
    assert bowl_contrast(walls, ViewTruth(distance, speck, view.normal, view.shadow), 7, box) == 0
    # grain of a few grey levels ties at the ends of the plain's range: still about 0
    narrow = rng.integers(50, 53, size).astype(np.uint8)
    assert abs(bowl_contrast(narrow, view, 7, box)) < 0.1
    # a bowl cut by the frame's edge is measured on what the frame holds
    edge = np.zeros(size, np.uint32)
    edge[100:120, 0:30] = 7
    shaded = image.copy()
    shaded[100:120, 0:30] = 60
    edge_view = ViewTruth(distance, edge, view.normal, view.shadow)
    assert bowl_contrast(shaded, edge_view, 7, (0, 100, 29, 119)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="grey plane"):
        bowl_contrast(np.dstack([walls] * 3), view, 7, box)


def test_the_shadow_map_is_where_the_picture_is_in_shadow():
    from roverpipeline.synth.generate import site_cameras
    from roverpipeline.synth.render import cast, pixel_angle, pixel_grid, render_view, shade
    from roverpipeline.synth.rigs import make_rig
    from roverpipeline.synth.truth import plain_shadow_share

    site = build_site(OPTIONS, 0)
    camera = site_cameras(make_rig(OPTIONS.rig, OPTIONS.size), site.stops[0])["left"]
    low = np.array([np.cos(np.radians(6.0)), 0.0, np.sin(np.radians(6.0))])
    high = np.array([0.0, np.cos(np.radians(70.0)), np.sin(np.radians(70.0))])
    radiance, view = render_view(site.scene, camera, low, supersample=False)
    origins, directions = camera.unproject(pixel_grid(*camera.image_size))
    hits = cast(site.scene, origins, directions, ray_spacing=pixel_angle(camera))
    ambient_only = shade(site.scene, hits, directions, low, np.zeros(len(directions), bool))
    shadow = view.shadow.ravel()
    assert shadow.any()
    plain = (hits.instance == 0) & np.isfinite(hits.range)
    assert np.all(hits.normal[plain, 2] > 0)  # the ground is seen from above, even at grazing rays
    np.testing.assert_allclose(radiance.ravel()[shadow], ambient_only[shadow])
    assert np.any(shadow & (hits.normal @ low > 0))  # cast shadows: facing the sun, yet dark
    sunny = ~shadow & np.isfinite(hits.range)
    assert np.all(radiance.ravel()[sunny] > ambient_only[sunny])  # lit pixels all get the sun
    _, overhead = render_view(site.scene, camera, high, supersample=False)
    assert overhead.shadow.mean() < 0.5 * view.shadow.mean()  # a low sun casts long shadows
    # the grain alone shadows some of the bare plain under a 6 deg sun, next to none at 70 deg
    assert plain_shadow_share(view) > 0.02 > plain_shadow_share(overhead)
    _, supersampled = render_view(site.scene, camera, low, supersample=True)
    np.testing.assert_array_equal(supersampled.shadow, view.shadow)  # truth at pixel centres
