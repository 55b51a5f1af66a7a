"""Real stereo, checked against what is known of the rover rather than against our own numbers:
the Mars 2020 NavCam pair of sol 1280, as a user has it (the feed's JSON beside its PNGs in a
flat folder), through the nightly stages."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from roverpipeline.cli.common import Output
from roverpipeline.cli.reconstruct import print_reconstruction
from roverpipeline.flows.reconstruct import reconstruct_stages
from roverpipeline.storage import open_store
from roverpipeline.tasks import detect, enhance, ingest, match, triangulate
from roverpipeline.tasks.readers import decode_image
from rovervision.camera import StereoRig, parse_model
from rovervision.ground import check_ground

NAME = "_1280_0780577966_409ECM_N0600186NCAM00301_01_295J"
COPIES = Path(__file__).resolve().parent / "data" / "realdata"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "m2020_raw_api_pair"
CAMERA_HEIGHT_M = 1.89  # the NavCams above the ground under the rover
BASELINE_M = 0.4244


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    if not (SHARED / f"NLF{NAME}.png").is_file():
        pytest.skip("the real Mars 2020 PNGs are in the project's shared folder, absent here")
    drop = tmp_path_factory.mktemp("m2020-real")
    for side in ("NLF", "NRF"):
        shutil.copy(COPIES / f"{side}{NAME}.json", drop)
        shutil.copy(SHARED / f"{side}{NAME}.png", drop)
    store = open_store(str(tmp_path_factory.mktemp("store")))
    made = {"drop": str(drop)}
    for module, conf in (
        (ingest, ingest.IngestConfig()),
        (enhance, enhance.EnhanceConfig()),
        (detect, detect.DetectConfig()),
        (match, match.MatchStageConfig()),
        (triangulate, triangulate.TriangulateConfig(method="cahv")),
    ):
        made |= module.stage.execute(conf, made, store).outputs
    return store, made


def test_the_pair_ingests_with_nothing_left_over(staged):
    store, made = staged
    assert made["products"].rows == 2 and made["pairs"].rows == 1
    (pair,) = store.read_table(made["pairs"]).to_pylist()
    rig = StereoRig(
        parse_model(pair["left_model"], units="m"), parse_model(pair["right_model"], units="m")
    )
    assert rig.baseline == pytest.approx(BASELINE_M, abs=5e-4)


def test_the_ground_lies_under_the_rover_and_the_objects_on_it(staged):
    store, made = staged
    (pair,) = store.read_table(made["pairs"]).to_pylist()
    rig = StereoRig(
        parse_model(pair["left_model"], units="m"), parse_model(pair["right_model"], units="m")
    )
    images = sorted(store.read_table(made["enhanced"]).to_pylist(), key=lambda r: r["side"])
    ground = check_ground(decode_image(images[0]), decode_image(images[1]), rig)
    assert ground.ok and ground.n_inliers > 300
    assert ground.camera_height_m == pytest.approx(CAMERA_HEIGHT_M, abs=0.03)
    assert ground.tilt_deg < 5.0  # the rover frame's x-y plane is its deck
    objects = store.read_table(made["objects"]).to_pylist()
    assert objects  # the detector finds few objects in a Mars scene; each must sit on the ground
    points = np.array([[o["x_m"], o["y_m"], o["z_m"]] for o in objects])
    heights = ground.height_above(points, rig.left.center)
    assert np.all((heights > -0.1) & (heights < 1.5)), heights


def test_check_geometry_tells_the_same_from_the_store(staged):
    from typer.testing import CliRunner

    from roverpipeline.cli.main import app

    store, _ = staged
    said = CliRunner().invoke(app, ["check-geometry", "--store", store.uri], terminal_width=250)
    assert said.exit_code == 0, said.output
    row = next(line for line in said.output.splitlines() if "NLF_1" in line)
    cells = [c.strip() for c in row.split("│") if c.strip()]
    height, tilt, baseline = (float(c) for c in cells[3:6])
    assert height == pytest.approx(CAMERA_HEIGHT_M, abs=0.03) and tilt < 5.0
    assert baseline == pytest.approx(BASELINE_M, abs=5e-4)
    missing = CliRunner().invoke(app, ["check-geometry", "--store", store.uri, "--pair", "no-such"])
    assert missing.exit_code == 2 and "no pair 'no-such'" in missing.output


def test_a_thumbnail_pair_is_placed_but_fails_its_empty_cloud(tmp_path, capsys):
    """The pair as 160x120 thumbnails, their models scaled to them: stereo ranges a few
    percent of the frame, none sure enough to be a point of the cloud. The site is placed;
    the cross-check fails `cloud_empty` and says why, where it used to pass every check with
    no cloud, no DEM and no files."""
    if not (SHARED / f"NLF{NAME}.png").is_file():
        pytest.skip("the real Mars 2020 PNGs are in the project's shared folder, absent here")
    drop, shrink = tmp_path / "drop", 8
    drop.mkdir()
    for side in ("NLF", "NRF"):
        record = json.loads((COPIES / f"{side}{NAME}.json").read_text())
        parts = record["camera"]["camera_model_component_list"].split(";")
        axis, h, v = (np.array(json.loads(f"[{p.strip('()')}]")) for p in parts[1:4])
        # pixel centres: x' = (x + 0.5) / shrink - 0.5
        for at, vector in ((2, h), (3, v)):
            scaled = (vector + 0.5 * axis) / shrink - 0.5 * axis
            parts[at] = "(" + ",".join(f"{x:.6f}" for x in scaled) + ")"
        record["camera"]["camera_model_component_list"] = ";".join(parts)
        record["extended"] |= {"dimension": "(160,120)", "scaleFactor": str(4 * shrink)}
        (drop / f"{side}{NAME}.json").write_text(json.dumps(record))
        image = cv2.imread(str(SHARED / f"{side}{NAME}.png"), cv2.IMREAD_UNCHANGED)
        small = cv2.resize(image, (160, 120), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(drop / f"{side}{NAME}.png"), small)
    store = open_store(str(tmp_path / "store"))
    made = {"drop": str(drop), "out": str(tmp_path / "out")}
    counts: dict = {}
    for stage, conf in reconstruct_stages(with_export=True):
        done = stage.execute(conf, {n: made[n] for n in stage.inputs if n in made}, store)
        made, counts = made | done.outputs, counts | done.counts
    checks = store.read_table(made["checks"]).to_pylist()
    (empty,) = [c for c in checks if c["check"] == "cloud_empty"]
    assert not empty["passed"] and "no range of its 1 placed frame" in empty["detail"]
    assert all(c["passed"] for c in checks if c["check"].startswith("place_"))
    # the command's summary names the failure and why
    result = {name: made[name].to_dict() for name in ("poses", "checks", "site_models", "exports")}
    result["counts"] = counts
    said = Output(as_json=True)
    print_reconstruction(said, result, store.uri)
    (failed,) = said.document["failed_checks"]
    assert failed["check"] == "cloud_empty" and failed["detail"] == empty["detail"]
    print_reconstruction(Output(as_json=False), result, store.uri)
    assert f"1 > 0 flag: {empty['detail']}" in " ".join(capsys.readouterr().out.split())
