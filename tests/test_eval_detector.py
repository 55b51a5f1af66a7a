"""`rover-vision eval-detector` on a synthetic drop's held-out sites and on a COCO split."""

from __future__ import annotations

import json
import shutil

import cv2
import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.training.eval_detector import coco_images, synth_images
from rovervision.detect import NMS_IOU

KEYS = {"map50", "map50_95", "precision", "recall"}


@pytest.fixture(scope="module")
def drop(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval-drop")
    generate(
        root,
        SynthOptions(
            sites=2, frames=2, seed=21, size=(320, 320), val_fraction=0.0, test_fraction=0.5
        ),
    )
    return root


def test_synthetic_test_sites_are_scored_with_overlays(drop, tmp_path):
    out = tmp_path / "scores.json"
    result = CliRunner().invoke(
        app,
        [
            "eval-detector",
            "--synth",
            str(drop),
            "--json",
            str(out),
            "--overlay",
            str(tmp_path / "ov"),
            "--threads",
            "1",
        ],
        terminal_width=120,
    )
    assert result.exit_code == 0, result.output
    scores = json.loads(out.read_text())
    assert KEYS <= set(scores) and set(scores["per_class"]) == {"crater", "rock", "artifact"}
    assert all(KEYS == set(v) for v in scores["per_class"].values())
    images = synth_images(drop)
    assert scores["n_images"] == len(images) == 4  # one test site, two pairs, both cameras
    assert sum(scores["n_truth"].values()) == sum(len(i.truth) for i in images) > 0
    assert len(list((tmp_path / "ov").glob("*.png"))) == 4
    assert "mAP50" in result.output and len(scores["model_sha256"]) == 64
    assert scores["iou_threshold"] == NMS_IOU  # the pipeline's NMS unless told otherwise


def test_nms_overlap_can_be_set_and_is_recorded(drop, tmp_path):
    out = tmp_path / "scores.json"
    args = ["eval-detector", "--synth", str(drop), "--json", str(out), "--iou", "0.7"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["iou_threshold"] == 0.7


def test_coco_split_maps_boulders_to_rocks_and_drops_areas(drop, tmp_path):
    split = tmp_path / "test"
    split.mkdir()
    images = synth_images(drop)[:2]
    categories = [
        {"id": 1, "name": "artifact"},
        {"id": 2, "name": "boulder"},
        {"id": 3, "name": "crater"},
        {"id": 4, "name": "rock"},
        {"id": 5, "name": "rocky region"},
    ]
    coco = {"categories": categories, "images": [], "annotations": []}
    for k, image in enumerate(images):
        name = f"{k}.jpg"
        cv2.imwrite(
            str(split / name), cv2.cvtColor(cv2.imread(str(image.path), 0), cv2.COLOR_GRAY2BGR)
        )
        coco["images"].append({"id": k, "file_name": name, "width": 320, "height": 320})
        coco["annotations"].append(
            {"id": 10 * k, "image_id": k, "category_id": 2, "bbox": [10, 10, 40, 40]}
        )
        coco["annotations"].append(
            {"id": 10 * k + 1, "image_id": k, "category_id": 5, "bbox": [0, 0, 300, 300]}
        )
    overhang = {"id": 100, "image_id": 0, "category_id": 3, "bbox": [300, 290, 20.7, 30.4]}
    sliver = {"id": 101, "image_id": 1, "category_id": 3, "bbox": [319.5, 10, 4, 4]}
    coco["annotations"] += [overhang, sliver]
    (split / "_annotations.coco.json").write_text(json.dumps(coco))
    loaded = coco_images(split)
    assert [[t.cls for t in i.truth] for i in loaded] == [["rock", "crater"], ["rock"]]
    assert loaded[0].truth[1].box == (300, 290, 320, 320)  # clipped as for training
    out = tmp_path / "coco.json"
    result = CliRunner().invoke(app, ["eval-detector", "--coco", str(split), "--json", str(out)])
    assert result.exit_code == 0, result.output
    scores = json.loads(out.read_text())
    assert scores["n_truth"] == {"crater": 1, "rock": 2, "artifact": 0}
    assert scores["per_class"]["artifact"]["map50"] is None  # no true artifacts: null, not NaN
    # 40 px boxes on a 320 px image are 60 px at the 480 px input: large there, medium here;
    # the clipped 20x30 crater is 30x45 px there: medium
    assert {band: v["n_truth"] for band, v in scores["by_size"].items()} == {
        "small": 0,
        "medium": 1,
        "large": 2,
    }
    assert "by size" in result.output


def _one_image_split(drop, folder, categories, width=320):
    """A COCO split of one synthetic frame, its one box in the first category."""
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), cv2.imread(str(synth_images(drop)[0].path), 0))
    coco = {
        "categories": categories,
        "images": [{"id": 0, "file_name": "a.png", "width": width, "height": 320}],
        "annotations": [{"id": 0, "image_id": 0, "category_id": 1, "bbox": [10, 10, 40, 40]}],
    }
    (folder / "_annotations.coco.json").write_text(json.dumps(coco))
    return folder


def test_coco_splits_that_would_score_wrongly_are_refused(drop, tmp_path):
    runner = CliRunner()
    renamed = _one_image_split(drop, tmp_path / "renamed", [{"id": 1, "name": "Crater"}])
    result = runner.invoke(
        app, ["eval-detector", "--coco", str(renamed), "--json", "x"], terminal_width=200
    )
    assert result.exit_code == 2 and "['Crater'] have no mapping" in result.output
    crater = [{"id": 1, "name": "crater"}]
    resized = _one_image_split(drop, tmp_path / "resized", crater, width=300)
    result = runner.invoke(
        app, ["eval-detector", "--coco", str(resized), "--json", "x"], terminal_width=200
    )
    assert result.exit_code == 2
    assert "a.png: is 320x320, its annotation says 300x320" in result.output.replace("\n", "")
    missing = _one_image_split(drop, tmp_path / "missing", crater)
    (missing / "a.png").unlink()
    result = runner.invoke(
        app, ["eval-detector", "--coco", str(missing), "--json", "x"], terminal_width=200
    )
    assert result.exit_code == 2 and "a.png: no such image file" in result.output.replace("\n", "")


def test_bad_input_is_named(drop, tmp_path):
    runner = CliRunner()
    both = runner.invoke(
        app, ["eval-detector", "--synth", str(drop), "--coco", str(drop), "--json", "x"]
    )
    assert both.exit_code == 2 and "exactly one" in both.output
    missing = runner.invoke(app, ["eval-detector", "--coco", str(tmp_path), "--json", "x"])
    assert missing.exit_code == 2 and "_annotations.coco.json" in missing.output
    broken = tmp_path / "broken"
    shutil.copytree(drop / "yolo", broken / "yolo")
    shutil.copytree(drop / "nav", broken / "nav")
    label = next((broken / "yolo" / "labels" / "test").glob("*.txt"))
    label.write_text("rock 0.5 0.5 0.1\n")
    bad = runner.invoke(
        app, ["eval-detector", "--synth", str(broken), "--json", "x"], terminal_width=200
    )
    assert bad.exit_code == 2 and f"{label.name}:1" in bad.output.replace("\n", "")
    label.write_text("7 0.5 0.5 0.1 0.1\n")  # a class id the detector has not
    bad = runner.invoke(
        app, ["eval-detector", "--synth", str(broken), "--json", "x"], terminal_width=200
    )
    assert bad.exit_code == 2 and f"{label.name}:1" in bad.output.replace("\n", "")
    twice = runner.invoke(
        app,
        ["eval-detector", "--synth", str(drop), "--synth", str(drop), "--json", "x"],
        terminal_width=200,
    )
    assert twice.exit_code == 2 and "named" in twice.output
