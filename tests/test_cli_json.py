"""`--json` on the commands that print tables: one JSON document on stdout, alone, holding the
facts of the tables (ids in full, numbers as numbers), with the exit status of the tables."""

from __future__ import annotations

import json
import math
import shutil
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from camera_fixtures import ISRO
from typer.testing import CliRunner

from roverpipeline.cli.common import plain
from roverpipeline.cli.main import app
from roverpipeline.schemas import QuarantineEntry, SchemaSpec, register
from roverpipeline.storage import ArtifactStore, ModelRegistry, append_quarantine, open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.synth.objects import CLASSES

runner = CliRunner()
ROWS = register(SchemaSpec("cli_json_rows", 1, pa.schema([("value", pa.int64())])))
# the drop of tests/test_export.py (rendered once a session): objects in both pairs, one site
SITE = SynthOptions(sites=1, frames=2, seed=9, size=(256, 256))
LEFT, RIGHT = ISRO / "ch3_nav_left_cahv.txt", ISRO / "ch3_nav_right_cahv.txt"

# every command that prints a table
TABLE_COMMANDS = (
    ["demo"],
    ["nightly"],
    ["depth"],
    ["reconstruct"],
    ["perceive"],
    ["check-geometry"],
    ["store", "catalog"],
    ["store", "quarantine"],
    ["store", "models"],
    ["store", "gc"],
    ["store", "verify"],
    ["camera", "show"],
    ["camera", "rig"],
    ["build-training-set"],
    ["eval-site"],
    ["eval-detector"],
    ["eval-distances"],
    ["eval-depth"],
    ["train-ann"],
)


def _json(*args: str, code: int = 0) -> dict:
    """The document `rover-vision ARGS --json` prints; stdout holds nothing else."""
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == code, result.output
    return json.loads(result.stdout)


@pytest.mark.parametrize("command", TABLE_COMMANDS, ids=" ".join)
def test_every_table_command_documents_its_json(command):
    shown = runner.invoke(app, [*command, "--help"], terminal_width=200)
    assert shown.exit_code == 0, shown.output
    said = " ".join(shown.output.replace("│", " ").split())
    assert "--json" in said and "stdout" in said and "stderr" in said


def test_json_holds_strict_values():
    when = datetime(2026, 12, 24, 18, 0, tzinfo=timezone.utc)
    value = {"a": (1.5, math.nan), "b": np.float32(2.0), "c": np.arange(2), "d": when}
    assert plain(value) == {"a": [1.5, None], "b": 2.0, "c": [0, 1], "d": when.isoformat()}
    assert plain({"path": Path("x") / "y", "inf": math.inf}) == {"path": "x/y", "inf": None}


def test_camera_show_and_rig():
    from rovervision.camera import StereoRig, read_model

    left, right = read_model(LEFT, units="mm"), read_model(RIGHT, units="mm")
    shown = _json("camera", "show", str(LEFT), "--units", "mm")
    assert shown["model"] == "CAHV" and shown["image_size_px"] == [1024, 1024]
    assert shown["hs_vs_px"] == [left.hs, left.vs] and shown["c_m"] == left.center.tolist()
    rig = _json("camera", "rig", str(LEFT), str(RIGHT), "--units", "mm")
    stereo = StereoRig(left, right)
    assert rig["rig_id"] == stereo.rig_id and len(rig["rig_id"]) == 64
    assert rig["baseline_m"] == stereo.baseline
    assert [step["range_m"] for step in rig["range_steps"]] == [1, 5, 10, 20]
    steps = [step["cm_per_px"] for step in rig["range_steps"]]
    assert steps == sorted(steps) and all(isinstance(step, float) for step in steps)


@pytest.fixture(scope="module")
def small_store(tmp_path_factory) -> ArtifactStore:
    """Two committed artifacts, three quarantined items and a registered model."""
    store = open_store(str(tmp_path_factory.mktemp("json-store") / "store"))
    for n in (1, 2):
        with store.writer("demo", ROWS, stage_version=1, params={"n": n}) as out:
            out.write(pa.table({"value": list(range(n))}))
    append_quarantine(
        store,
        [
            QuarantineEntry("nav/a.png", "ingest", "truncated_png", "a.png: PNG ends early"),
            QuarantineEntry("nav/b.xml", "ingest", "bad_label", "b.xml: not XML"),
            QuarantineEntry("nav/c.png", "ingest", "truncated_png", "c.png: PNG ends early"),
        ],
    )
    ModelRegistry(store).register(
        b"not really onnx", name="ann", rig_id="f" * 64, card="# card", metrics={"mae_cm": 2.5}
    )
    return store


def test_store_catalog_quarantine_and_models(small_store):
    catalog = _json("store", "catalog", small_store.uri)
    manifests = small_store.catalog().to_pylist()
    assert catalog["store"] == small_store.uri
    assert [(a["stage"], a["key"]) for a in catalog["artifacts"]] == [
        (m["stage"], m["key"]) for m in manifests
    ]
    assert sorted(a["rows"] for a in catalog["artifacts"] if a["stage"] == "demo") == [1, 2]
    assert all(a["schema_version"] == 1 for a in catalog["artifacts"] if a["stage"] == "demo")
    datetime.fromisoformat(catalog["artifacts"][0]["created"])
    quarantined = _json("store", "quarantine", small_store.uri)
    assert quarantined["counts_by_code"] == {"truncated_png": 2, "bad_label": 1}
    assert sorted(item["item"] for item in quarantined["items"]) == [
        "nav/a.png",
        "nav/b.xml",
        "nav/c.png",
    ]
    (model,) = _json("store", "models", small_store.uri)["models"]
    assert len(model["sha256"]) == 64 and model["rig_id"] == "f" * 64
    assert model["onnx_bytes"] == len(b"not really onnx") and model["metrics"] == {"mae_cm": 2.5}


def test_store_gc_lists_then_removes(tmp_path):
    store = open_store(str(tmp_path / "store"))
    with store.writer("demo", ROWS, stage_version=1, params={"n": 1}) as out:
        out.write(pa.table({"value": [1]}))
    stray = f"artifacts/demo/{out.ref.key}/data/.part-0.parquet.0.tmp"
    (tmp_path / "store" / stray).write_bytes(b"PAR1 half a file")
    listed = _json("store", "gc", store.uri, "--grace-hours", "0")
    assert listed["applied"] is False and listed["removed"] == [] and listed["grace_hours"] == 0
    assert [(g["path"], g["bytes"]) for g in listed["garbage"]] == [(stray, 16)]
    applied = _json("store", "gc", store.uri, "--grace-hours", "0", "--apply")
    assert applied["applied"] is True and applied["removed"] == [stray] and applied["kept"] == 0
    assert not (tmp_path / "store" / stray).exists()


def test_store_verify_keeps_its_exit_status(tmp_path):
    store = open_store(str(tmp_path / "store"))
    with store.writer("demo", ROWS, stage_version=1, params={"n": 1}) as out:
        out.write(pa.table({"value": [1]}))
    assert _json("store", "verify", store.uri) == {
        "store": store.uri,
        "problems": [],
        "checked": 1,
        "broken": 0,
        "removed": [],
        "remaining": 0,
    }
    (entry,) = store.manifest(out.ref).files
    (tmp_path / "store" / entry.path).unlink()
    found = _json("store", "verify", store.uri, code=1)
    assert found["broken"] == 1 and found["remaining"] == 1
    assert found["problems"] == [
        {
            "stage": "demo",
            "key": out.ref.key,
            "path": entry.path,
            "problem": "missing",
            "repairable": True,
        }
    ]
    repaired = _json("store", "verify", store.uri, "--repair")
    assert repaired["removed"] == [{"stage": "demo", "key": out.ref.key}]


def test_errors_go_to_stderr_and_stdout_stays_empty(tmp_path):
    result = runner.invoke(app, ["store", "catalog", str(tmp_path / "typo"), "--json"])
    assert result.exit_code == 2 and result.stdout == ""
    assert "typo: no store there" in " ".join(result.stderr.split())
    table = runner.invoke(app, ["store", "catalog", str(tmp_path / "typo")])
    assert "no store there" in table.stdout  # without --json, as before


@pytest.fixture(scope="module")
def demo_run(prefect_api, synth_drop, tmp_path_factory) -> tuple[Path, dict]:
    """`demo --json` on a small drop put where the demo keeps its own, so that it renders
    nothing: (its --out folder, its document)."""
    out = tmp_path_factory.mktemp("demo")
    drop = synth_drop(SITE)
    shutil.copytree(drop, out / "drop")
    with prefect_api.active():
        document = _json("demo", "--out", str(out))
    return out, document


@pytest.fixture()
def demo_store(demo_run, tmp_path) -> tuple[Path, Path]:
    """The demo's --out folder, and a copy of its store for the test's own artifacts."""
    out, _ = demo_run
    shutil.copytree(out / "store", tmp_path / "store")
    return out, tmp_path / "store"


@pytest.mark.slow
@pytest.mark.long
def test_demo_and_nightly_hold_the_stores_tables(demo_run, prefect_server):
    out, demo = demo_run
    store = open_store(str(out / "store"))
    (manifest,) = store.catalog("triangulate").to_pylist()
    objects = store.read_table(store.ref("triangulate", manifest["key"])).to_pylist()
    assert demo["counts"]["objects"] == len(objects) == len(demo["objects"]) > 0
    by_id = {(o["pair_id"], o["object"]): o["range_m"] for o in objects}
    assert {(o["pair_id"], o["object"]): o["range_m"] for o in demo["objects"]} == by_id
    ranges = [o["range_m"] for o in demo["objects"]]
    assert ranges == sorted(ranges)  # nearest first, as the table
    assert demo["counts"]["detections"] == len(demo["detections"])
    assert len(demo["detector_sha256"]) == 64 and Path(demo["report"]).is_file()
    assert not demo["reused"] and demo["drop"] == str(out / "drop" / "nav")
    again = _json("nightly", str(out / "drop"), "--store", str(out / "store"))
    assert again["reused"] and again["counts"] == demo["counts"]
    assert again["products_key"] == demo["products_key"]


@pytest.mark.slow
@pytest.mark.long
def test_check_geometry(demo_run):
    out, demo = demo_run
    pairs = {o["pair_id"] for o in demo["objects"]}
    ground = _json("check-geometry", "--store", str(out / "store"))
    assert {row["pair_id"] for row in ground["pairs"]} >= pairs
    for row in ground["pairs"]:
        assert row["baseline_m"] > 0 and isinstance(row["keypoints"], int)


@pytest.mark.slow
@pytest.mark.long
def test_perceive(synth_drop):
    drop = synth_drop(SITE) / "nav"
    left, right = (  # the first pair's
        min((drop / "data" / "calibrated").glob(f"*/*_{side}_*.png")) for side in ("ncl", "ncr")
    )
    rig = [str(drop / "calibration" / f"ch3_nav_{side}_cahv.txt") for side in ("left", "right")]
    found = _json("perceive", str(left), str(right), "--rig", *rig, "--units", "mm")
    assert set(found) == {"objects", "rejected", "milliseconds"} and found["objects"]
    ranges = [o["range_m"] for o in found["objects"]]
    assert ranges == sorted(ranges)  # nearest first, as the table ranks them
    assert [o["rank"] for o in found["objects"]] == list(range(1, len(ranges) + 1))
    assert {o["class"] for o in found["objects"]} <= set(CLASSES)
    assert found["milliseconds"]["pair"] > 0


@pytest.mark.slow
@pytest.mark.long
def test_depth_and_eval_depth(demo_store, prefect_server, tmp_path):
    out, store = demo_store
    made = _json("depth", str(out / "drop"), "--store", str(store))
    assert made["previews"] == str(tmp_path / "depth-previews")
    assert {row["map"] for row in made["maps"]} == {"stereo", "fused"}
    assert all(0 < row["valid_share"] <= 1 for row in made["maps"])
    truth = str(out / "drop" / "truth")
    args = ["eval-depth", "--drop", str(out / "drop"), "--truth", truth, "--store", str(store)]
    scored = runner.invoke(app, [*args, "--json", "-"])  # the maps above, found
    assert scored.exit_code == 0, scored.output
    figures = json.loads(scored.stdout)
    assert figures["n_frames"] == 2 and set(figures["maps"]) >= {"stereo", "fused"}
    assert not (Path.cwd() / "depth-errors").exists()  # no error maps without a JSON file


@pytest.mark.slow
@pytest.mark.long
def test_build_training_set_prints_what_it_writes(demo_store, prefect_server, tmp_path):
    _, store = demo_store
    args = ["build-training-set", "--store", str(store), "--json"]
    written = runner.invoke(app, [*args, str(tmp_path / "summary.json")])
    assert written.exit_code == 0, written.output
    assert "training sets of" in written.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    printed = runner.invoke(app, [*args, "-"])  # the same sets, found labelled
    assert printed.exit_code == 0, printed.output
    again = json.loads(printed.stdout)
    assert again["rigs"].keys() == summary["rigs"].keys() and again["pairs"] == summary["pairs"]
    assert again["labelled"] == 0 and summary["labelled"] == again["pairs"] > 0


@pytest.mark.slow
@pytest.mark.long
def test_reconstruct_and_eval_site(demo_store, prefect_server, tmp_path):
    out, store = demo_store
    truth = ["--poses", "truth", "--truth", str(out / "drop" / "truth")]
    args = [str(out / "drop"), "--store", str(store)]
    made = _json("reconstruct", *args, "--out", str(tmp_path / "sites"), *truth)
    (site,) = made["sites"]
    assert site["frames_placed"] == site["frames"] == 2 and site["cloud_points"] > 0
    assert {row["site_id"] for row in made["exports"]} == {site["site_id"]}
    assert made["files_written"] == len(made["exports"]) and made["files_unchanged"] == 0
    assert all(Path(row["path"]).is_file() for row in made["exports"])
    scored = runner.invoke(
        app, ["eval-site", "--drop", *args, "--truth", truth[-1], "--json", "-", *truth[:2]]
    )
    assert scored.exit_code == 0, scored.output
    figures = json.loads(scored.stdout)
    assert figures["poses"] == "truth" and list(figures["sites"]) == [site["site_id"]]
    assert figures["n_frames"] == 2 and figures["pose_center_error_mm"] < 1e-3
