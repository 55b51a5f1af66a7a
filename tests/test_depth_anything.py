"""Depth Anything V2 from a local folder: tiny random models saved in the test, loaded offline."""

from __future__ import annotations

import hashlib
import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")

from depth_anything_models import MAX_DEPTH, save_tiny_model

from rovervision.depth.depth_anything import DepthAnything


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


def test_a_relative_model_loads_offline_and_gives_a_map_at_the_image_size(relative_dir, no_network):
    offline_before = os.environ.get("HF_HUB_OFFLINE")
    model = DepthAnything(relative_dir)
    assert os.environ.get("HF_HUB_OFFLINE") == offline_before  # only while loading
    assert not model.metric and model.max_depth is None
    assert model.input_size == 56  # from preprocessor_config.json
    assert model.network_size(768, 1024) == (56, 70)  # short side 56, both multiples of 14
    np.testing.assert_allclose(model.mean, 0.5)
    np.testing.assert_allclose(model.std, 0.25)
    depth = model.predict(grey_frame())
    assert depth.shape == (768, 1024) and depth.dtype == np.float32
    assert np.isfinite(depth).all() and (depth >= 0).all()  # ReLU head


def test_a_metric_model_gives_metres_up_to_its_max_depth(metric_dir, no_network):
    model = DepthAnything(metric_dir, threads=1, input_size=40)
    assert model.metric and model.max_depth == MAX_DEPTH
    assert model.input_size == 42  # rounded to the patch
    depth = model.predict(grey_frame(700, 1000))
    assert depth.shape == (700, 1000) and depth.dtype == np.float32
    assert np.isfinite(depth).all()
    assert (depth > 0).all() and (depth <= MAX_DEPTH).all()
    assert depth.std() > 0  # a map, not one number spread over the frame


def test_bgr_and_16_bit_images_are_taken(metric_dir):
    model = DepthAnything(metric_dir, input_size=28)
    grey = grey_frame(300, 400)
    bgr = np.repeat(grey[:, :, None], 3, axis=2)
    np.testing.assert_allclose(model.predict(bgr), model.predict(grey), rtol=1e-5, atol=1e-4)
    wide = grey.astype(np.uint16) * 257  # the same picture on the full 16-bit scale
    np.testing.assert_allclose(model.predict(wide), model.predict(grey), rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        model.predict(grey.astype(np.float32))


def test_sha256_is_the_weights_file_hash_and_follows_the_weights(tmp_path):
    first = DepthAnything(save_tiny_model(tmp_path / "a", metric=True, seed=0))
    data = (tmp_path / "a" / "model.safetensors").read_bytes()
    assert first.sha256 == hashlib.sha256(data).hexdigest()
    again = DepthAnything(save_tiny_model(tmp_path / "b", metric=True, seed=0))
    other = DepthAnything(save_tiny_model(tmp_path / "c", metric=True, seed=1))
    assert again.sha256 == first.sha256 and other.sha256 != first.sha256


def one_line_error(excinfo) -> str:
    message = str(excinfo.value)
    assert "\n" not in message
    return message


def test_a_missing_folder_is_one_line_naming_it(tmp_path):
    folder = tmp_path / "no-such-weights"
    with pytest.raises(FileNotFoundError) as excinfo:
        DepthAnything(folder)
    assert str(folder) in one_line_error(excinfo) and "does not exist" in str(excinfo.value)


def test_a_folder_without_config_json_is_one_line_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError) as excinfo:
        DepthAnything(tmp_path)
    assert str(tmp_path) in one_line_error(excinfo) and "config.json" in str(excinfo.value)


def test_a_config_of_another_model_is_refused(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "dpt"}))
    with pytest.raises(ValueError) as excinfo:
        DepthAnything(tmp_path)
    assert str(tmp_path) in one_line_error(excinfo) and "not a Depth Anything" in str(excinfo.value)


def test_a_folder_without_weights_is_one_line_naming_it(metric_dir, tmp_path):
    (tmp_path / "config.json").write_text((metric_dir / "config.json").read_text())
    with pytest.raises(FileNotFoundError) as excinfo:
        DepthAnything(tmp_path)
    assert str(tmp_path) in one_line_error(excinfo) and "model.safetensors" in str(excinfo.value)
