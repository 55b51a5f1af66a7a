"""Depth Anything V2: tiny random weights folders exported to ONNX offline, and the exported file
run through onnxruntime as torch runs the folder."""

from __future__ import annotations

import ast
import hashlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
pytest.importorskip("onnx")

from depth_anything_models import MAX_DEPTH, save_tiny_model

from roverpipeline.training import export_depth_anything
from roverpipeline.training.export_depth_anything import (
    PARITY_TOLERANCE,
    export,
    load_model,
    torch_predict,
)
from rovervision.depth.depth_anything import DepthAnything
from rovervision.depth.mono_net import shipped_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def relative_dir(tmp_path_factory) -> Path:
    folder = save_tiny_model(tmp_path_factory.mktemp("da-relative"), metric=False)
    processor = {
        "size": {"height": 56, "width": 56},
        "image_mean": [0.5] * 3,
        "image_std": [0.25] * 3,
    }
    (folder / "preprocessor_config.json").write_text(json.dumps(processor))
    return folder


@pytest.fixture(scope="module")
def metric_dir(tmp_path_factory) -> Path:
    return save_tiny_model(tmp_path_factory.mktemp("da-metric"), metric=True)


@pytest.fixture(scope="module")
def relative_onnx(relative_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("da-relative-onnx") / "relative.onnx"
    return export(relative_dir, out, frame_size=(1024, 768)).out


@pytest.fixture(scope="module")
def metric_onnx(metric_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("da-metric-onnx") / "metric.onnx"
    return export(metric_dir, out, frame_size=(1000, 700), input_size=40).out


@pytest.fixture
def no_network(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError(f"network attempt: {args[:2]}")

    monkeypatch.setattr(socket, "getaddrinfo", refuse)
    monkeypatch.setattr(socket.socket, "connect", refuse)


def grey_frame(height: int = 768, width: int = 1024) -> np.ndarray:
    rng = np.random.default_rng(1)
    ramp = np.linspace(0, 200, width, dtype=np.float32)[None, :]
    return np.clip(ramp + rng.normal(0, 20, (height, width)), 0, 255).astype(np.uint8)


def torch_map(folder: Path, model: DepthAnything, image: np.ndarray) -> np.ndarray:
    """The folder's map by torch, on the runner's network input, at the image's size."""
    out = torch_predict(load_model(folder), model.preprocess(image))
    return cv2.resize(out, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_LINEAR)


def test_a_relative_model_exports_offline_with_its_metadata(relative_dir, tmp_path, no_network):
    offline_before = os.environ.get("HF_HUB_OFFLINE")
    out = tmp_path / "sub" / "relative.onnx"
    made = export(relative_dir, out, frame_size=(1024, 768))
    assert os.environ.get("HF_HUB_OFFLINE") == offline_before  # only while loading
    assert made.out == out and out.is_file() and not list(out.parent.glob("*.part"))
    assert made.sha256 == hashlib.sha256(out.read_bytes()).hexdigest()
    assert 0 <= made.max_diff <= made.allowed
    meta = DepthAnything(out).metadata
    assert meta["rover_vision.model"] == "depth-anything"
    assert meta["depth_estimation_type"] == "relative" and "max_depth" not in meta
    # short side 56 from preprocessor_config.json, both sides multiples of 14
    assert (meta["input_height"], meta["input_width"], meta["patch_size"]) == ("56", "70", "14")
    assert (
        json.loads(meta["image_mean"]) == [0.5] * 3 and json.loads(meta["image_std"]) == [0.25] * 3
    )
    weights = hashlib.sha256((relative_dir / "model.safetensors").read_bytes()).hexdigest()
    assert meta["weights_sha256"] == weights and meta["frame_size"] == "1024x768"
    assert "roverpipeline.training.export_depth_anything" in meta["made_by"]


def test_the_command_prints_the_file_its_hash_and_the_parity(metric_dir, tmp_path, capsys):
    out = tmp_path / "metric.onnx"
    made = export_depth_anything.main(
        ["--weights", str(metric_dir), "--out", str(out), "--input-size", "28"]
    )
    printed = capsys.readouterr().out
    assert f"wrote {out} (metric, max depth {float(MAX_DEPTH)} m; input 28x28)" in printed
    assert made.sha256 in printed and "max |onnxruntime - torch|" in printed


def test_the_relative_map_is_torchs_at_the_image_size(relative_dir, relative_onnx):
    model = DepthAnything(relative_onnx)
    assert not model.metric and model.max_depth is None
    assert model.input_shape == (56, 70)
    np.testing.assert_allclose(model.mean, 0.5)
    np.testing.assert_allclose(model.std, 0.25)
    frame = grey_frame()
    depth = model.predict(frame)
    assert depth.shape == (768, 1024) and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth >= 0).all()  # ReLU head
    reference = torch_map(relative_dir, model, frame)
    assert np.abs(depth - reference).max() <= PARITY_TOLERANCE * np.abs(reference).max()


def test_a_metric_map_is_metres_up_to_its_max_depth(metric_dir, metric_onnx):
    model = DepthAnything(metric_onnx, threads=1)
    assert model.metric and model.max_depth == MAX_DEPTH
    # input 40 rounds to 42; 1000 x 700 keeps its aspect at 56 x 42
    assert model.input_shape == (42, 56)
    frame = grey_frame(700, 1000)
    depth = model.predict(frame)
    assert depth.shape == (700, 1000) and depth.dtype == np.float32
    assert np.isfinite(depth).all()
    assert (depth > 0).all() and (depth <= MAX_DEPTH).all()
    assert depth.std() > 0  # a map, not one number spread over the frame
    reference = torch_map(metric_dir, model, frame)
    assert np.abs(depth - reference).max() <= PARITY_TOLERANCE * np.abs(reference).max()
    other = model.predict(grey_frame(300, 200))  # another aspect: squashed, mapped back
    assert other.shape == (300, 200) and (other > 0).all() and (other <= MAX_DEPTH).all()


def test_bgr_and_16_bit_images_are_taken(metric_onnx):
    model = DepthAnything(metric_onnx)
    grey = grey_frame(300, 400)
    bgr = np.repeat(grey[:, :, None], 3, axis=2)
    np.testing.assert_allclose(model.predict(bgr), model.predict(grey), rtol=1e-5, atol=1e-4)
    wide = grey.astype(np.uint16) * 257  # the same picture on the full 16-bit scale
    np.testing.assert_allclose(model.predict(wide), model.predict(grey), rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        model.predict(grey.astype(np.float32))


def test_sha256_is_the_onnx_files_and_follows_the_weights(metric_onnx, tmp_path):
    model = DepthAnything(metric_onnx)
    assert model.sha256 == hashlib.sha256(metric_onnx.read_bytes()).hexdigest()
    other = export(save_tiny_model(tmp_path / "c", metric=True, seed=1), tmp_path / "c.onnx")
    assert DepthAnything(other.out).sha256 == other.sha256 != model.sha256


def test_a_parity_failure_writes_nothing(relative_dir, tmp_path):
    out = tmp_path / "relative.onnx"
    with pytest.raises(ValueError) as excinfo:
        export(relative_dir, out, frame_size=(64, 64), tolerance=0.0)
    message = one_line_error(excinfo)
    assert str(relative_dir) in message and "differs from torch's" in message
    assert not out.exists() and not list(tmp_path.iterdir())


def one_line_error(excinfo) -> str:
    message = str(excinfo.value)
    assert "\n" not in message
    return message


def test_a_missing_folder_is_one_line_naming_it(tmp_path):
    folder = tmp_path / "no-such-weights"
    with pytest.raises(FileNotFoundError) as excinfo:
        export(folder, tmp_path / "out.onnx")
    assert str(folder) in one_line_error(excinfo) and "does not exist" in str(excinfo.value)


def test_a_folder_without_config_json_is_one_line_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError) as excinfo:
        export(tmp_path, tmp_path / "out.onnx")
    assert str(tmp_path) in one_line_error(excinfo) and "config.json" in str(excinfo.value)


def test_a_config_of_another_model_is_refused(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "dpt"}))
    with pytest.raises(ValueError) as excinfo:
        export(tmp_path, tmp_path / "out.onnx")
    assert str(tmp_path) in one_line_error(excinfo) and "not a Depth Anything" in str(excinfo.value)


def test_a_folder_without_weights_is_one_line_naming_it(metric_dir, tmp_path):
    (tmp_path / "config.json").write_text((metric_dir / "config.json").read_text())
    with pytest.raises(FileNotFoundError) as excinfo:
        export(tmp_path, tmp_path / "out.onnx")
    assert str(tmp_path) in one_line_error(excinfo) and "model.safetensors" in str(excinfo.value)


def test_the_command_says_an_error_in_one_line(tmp_path, capsys):
    with pytest.raises(SystemExit) as ended:
        export_depth_anything.main(["--weights", str(tmp_path / "none"), "--out", "x.onnx"])
    assert str(ended.value.code).startswith("error: ") and "\n" not in str(ended.value.code)


def test_a_file_that_is_not_onnx_is_one_line_naming_it(tmp_path):
    path = tmp_path / "model.onnx"
    path.write_bytes(b"not a model")
    with pytest.raises(ValueError) as excinfo:
        DepthAnything(path)
    assert str(path) in one_line_error(excinfo) and "not an ONNX model" in str(excinfo.value)


def test_another_kind_of_onnx_model_is_refused():
    path = shipped_path()  # the project's own monocular network
    with pytest.raises(ValueError) as excinfo:
        DepthAnything(path)
    message = one_line_error(excinfo)
    assert str(path) in message and "not a Depth Anything ONNX model" in message
    assert "roverpipeline.training.export_depth_anything" in message


def test_a_weights_folder_is_told_to_be_converted(relative_dir):
    with pytest.raises(ValueError) as excinfo:
        DepthAnything(relative_dir)
    message = one_line_error(excinfo)
    assert (
        str(relative_dir) in message
        and "python -m roverpipeline.training.export_depth_anything" in message
    )


def test_rovervision_imports_neither_torch_nor_transformers():
    """Inference is onnxruntime's: no module under rovervision/ imports torch or transformers,
    at the top or inside a function, and importing them all loads neither."""
    banned = {"torch", "transformers"}
    found = []
    for path in sorted((ROOT / "rovervision").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            found += [f"{path.name}: {n}" for n in names if n.split(".")[0] in banned]
    assert found == []
    code = (
        "import sys, pkgutil, importlib, rovervision\n"
        "import rovervision.depth.depth_anything\n"
        "for m in pkgutil.walk_packages(rovervision.__path__, 'rovervision.'):\n"
        "    importlib.import_module(m.name)\n"
        f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({sorted(banned)!r})))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    assert out.stdout.strip() == "[]"
