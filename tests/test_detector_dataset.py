"""COCO (Chang'e lunar scenes) to a grey YOLO dataset with the detector's three classes."""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from roverpipeline.training.detector_dataset import (
    convert_coco,
    grey_images_only,
    read_grey,
    write_png,
)

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "chandai_lunar_scene_coco"
CATEGORIES = [
    {"id": 0, "name": "objects"},
    {"id": 1, "name": "artifact"},
    {"id": 2, "name": "boulder"},
    {"id": 3, "name": "crater"},
    {"id": 4, "name": "rock"},
    {"id": 5, "name": "rocky region"},
    {"id": 6, "name": "rover path"},
]


def write_split(root: Path, folder: str, boxes: list[tuple[int, list[float]]]) -> None:
    (root / folder).mkdir(parents=True)
    image = np.zeros((100, 200, 3), np.uint8)
    image[..., 2] = 200  # red: the grey conversion must weigh channels, not take one
    cv2.imwrite(str(root / folder / "a.jpg"), image)
    annotations = [
        {"id": k, "image_id": 0, "category_id": c, "bbox": b, "area": 1.0, "iscrowd": 0}
        for k, (c, b) in enumerate(boxes)
    ]
    coco = {
        "categories": CATEGORIES,
        "images": [{"id": 0, "file_name": "a.jpg", "width": 200, "height": 100}],
        "annotations": annotations,
    }
    (root / folder / "_annotations.coco.json").write_text(json.dumps(coco))


def test_classes_are_mapped_and_boxes_clipped(tmp_path):
    source = tmp_path / "coco"
    write_split(
        source,
        "train",
        [
            (4, [10, 10, 20, 10]),  # rock
            (2, [50, 20, 30, 30]),  # boulder -> rock
            (3, [150, 50, 100, 100]),  # crater, clipped at the right and bottom edges
            (1, [0, 0, 10, 10]),  # artifact
            (5, [0, 0, 50, 50]),  # rocky region: dropped
            (6, [0, 0, 50, 50]),  # rover path: dropped
            (4, [199.5, 10, 5, 5]),  # a sliver after clipping: dropped
        ],
    )
    report = convert_coco(source, tmp_path / "yolo")
    lines = (tmp_path / "yolo" / "labels" / "train" / "a.txt").read_text().splitlines()
    classes = [int(line.split()[0]) for line in lines]
    assert classes == [1, 1, 0, 2]  # rock, rock, crater, artifact
    crater = [float(v) for v in lines[2].split()[1:]]
    np.testing.assert_allclose(crater, [0.875, 0.75, 0.25, 0.5])
    assert report.dropped == {"rocky region": 1, "rover path": 1, "sliver box": 1}
    grey = cv2.imread(str(tmp_path / "yolo" / "images" / "train" / "a.png"), cv2.IMREAD_UNCHANGED)
    assert grey.ndim == 2 and 50 < grey.mean() < 70  # 0.299 x 200
    assert "train: images/train" in (tmp_path / "yolo" / "data.yaml").read_text()


def test_unknown_categories_and_missing_splits_are_refused(tmp_path):
    source = tmp_path / "coco"
    write_split(source, "valid", [])
    coco = json.loads((source / "valid" / "_annotations.coco.json").read_text())
    coco["categories"].append({"id": 7, "name": "alien"})
    (source / "valid" / "_annotations.coco.json").write_text(json.dumps(coco))
    with pytest.raises(ValueError, match="alien"):
        convert_coco(source, tmp_path / "yolo")
    with pytest.raises(FileNotFoundError, match="no train"):
        convert_coco(tmp_path / "empty", tmp_path / "yolo2")


def test_a_malformed_coco_file_is_named(tmp_path):
    source = tmp_path / "coco"
    write_split(source, "train", [(4, [10, 10, 20, 10])])
    annotations_file = source / "train" / "_annotations.coco.json"
    coco = json.loads(annotations_file.read_text())
    coco["annotations"][0]["category_id"] = 99  # no such category
    annotations_file.write_text(json.dumps(coco))
    with pytest.raises(ValueError, match="train/_annotations.coco.json: not a COCO"):
        convert_coco(source, tmp_path / "yolo")


def test_a_file_that_is_not_json_is_named(tmp_path):
    source = tmp_path / "coco"
    write_split(source, "train", [])
    (source / "train" / "_annotations.coco.json").write_text("<html>not json</html>")
    with pytest.raises(ValueError, match="train/_annotations.coco.json: not a COCO"):
        convert_coco(source, tmp_path / "yolo")


def grey_alpha_png(grey: np.ndarray) -> bytes:
    """An 8-bit grey-and-alpha PNG (colour type 4), which OpenCV cannot write."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    height, width = grey.shape
    pixels = np.dstack([grey, np.full_like(grey, 255)]).reshape(height, 2 * width)
    rows = b"".join(b"\x00" + row.tobytes() for row in pixels)  # filter type 0 on each row
    header = struct.pack(">IIBBBBB", width, height, 8, 4, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows))
        + chunk(b"IEND", b"")
    )


def test_images_are_read_as_one_grey_channel_or_refused_by_name(tmp_path):
    grey = np.arange(60, dtype=np.uint8).reshape(6, 10)
    (tmp_path / "grey-alpha.png").write_bytes(grey_alpha_png(grey))
    np.testing.assert_array_equal(read_grey(tmp_path / "grey-alpha.png"), grey)
    bgra = np.dstack([np.zeros((6, 10, 2), np.uint8), np.full((6, 10), 200, np.uint8), grey])
    cv2.imwrite(str(tmp_path / "bgra.png"), bgra)
    assert read_grey(tmp_path / "bgra.png").shape == (6, 10)  # weighed like BGR, alpha dropped
    assert 55 < read_grey(tmp_path / "bgra.png").mean() < 65  # 0.299 x 200
    deep = (grey.astype(np.uint16) * 1000).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "deep.png"), deep)
    assert read_grey(tmp_path / "deep.png").dtype == np.uint16
    cv2.imwrite(str(tmp_path / "float.tiff"), grey.astype(np.float32))
    with pytest.raises(ValueError, match="float.tiff: has float32 pixels"):
        read_grey(tmp_path / "float.tiff")
    with pytest.raises(FileNotFoundError, match="gone.png: no such image file"):
        read_grey(tmp_path / "gone.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="junk.png: does not decode"):
        read_grey(tmp_path / "junk.png")


def test_an_image_that_cannot_be_written_raises(tmp_path):
    with pytest.raises(OSError, match="no-such-folder/a.png: the image could not be written"):
        write_png(tmp_path / "no-such-folder" / "a.png", np.zeros((4, 4), np.uint8))


@pytest.mark.skipif(not REAL.exists(), reason="the shared real-data folder is not on this machine")
def test_real_change_splits(tmp_path):
    report = convert_coco(REAL, tmp_path / "yolo")
    assert report.images == {"train": 1089, "val": 99, "test": 48}
    assert report.boxes["train"] == {"crater": 755, "rock": 1844, "artifact": 750}
    assert report.boxes["test"] == {"crater": 21, "rock": 88, "artifact": 16}
    assert report.dropped["rocky region"] == 694 and report.dropped["rover path"] == 287
    assert grey_images_only(tmp_path / "yolo" / "images" / "val")
