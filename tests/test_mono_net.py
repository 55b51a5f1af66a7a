"""Our monocular depth network: the shipped ONNX model as the core runs it (no torch), its
errors, the training set's targets, and a training run small enough for a test."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from rovervision.depth.mono_net import MonoNet
from rovervision.shipped import models_dir

SHIPPED = models_dir() / "depth-mono.onnx"


@pytest.fixture(scope="module")
def shipped():
    return MonoNet()  # the default: models/depth-mono.onnx


@pytest.fixture(scope="module")
def drop(tmp_path_factory):
    """One rendered pair of a seed no training drop used."""
    from roverpipeline.synth.generate import SynthOptions, generate

    root = tmp_path_factory.mktemp("mono-drop")
    generate(root, SynthOptions(sites=1, frames=1, seed=4243, size=(256, 256)))
    return root


def test_the_shipped_model_maps_a_grey_frame_at_its_own_size(shipped):
    assert shipped.path == SHIPPED and shipped.metric is False
    assert shipped.sha256 == hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    assert shipped.metadata["rover_vision.model"] == "mono-depth"
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (1024, 1024), dtype=np.uint8)
    out = shipped.predict(grey)
    assert out.shape == (1024, 1024) and out.dtype == np.float32
    assert np.isfinite(out).all() and (out > 0).all()  # softplus: positive


def test_a_bgr_or_16_bit_frame_of_any_size_is_mapped(shipped):
    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 256, (300, 420, 3), dtype=np.uint8)
    out = shipped.predict(bgr)
    assert out.shape == (300, 420) and np.isfinite(out).all()
    grey16 = rng.integers(0, 65536, (200, 256), dtype=np.uint16)
    assert shipped.predict(grey16).shape == (200, 256)
    with pytest.raises(ValueError, match="uint8 or uint16"):
        shipped.predict(bgr.astype(np.float32))
    with pytest.raises(ValueError, match="grey or BGR"):
        shipped.predict(np.zeros((8, 8, 4), np.uint8))


def test_the_ground_below_is_nearer_than_the_horizon(shipped, drop):
    """On a rendered frame the bottom rows of the map are larger (nearer) than the rows just
    below the horizon."""
    import cv2

    from rovervision.enhance import clahe

    left = min((drop / "nav" / "data" / "calibrated").rglob("*_ncl_*.png"))
    out = shipped.predict(clahe(cv2.imread(str(left), cv2.IMREAD_UNCHANGED)))
    assert np.median(out[-20:]) > np.median(out[100:120])


def test_errors_name_the_file(tmp_path):
    missing = tmp_path / "none.onnx"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        MonoNet(missing)
    text = tmp_path / "text.onnx"
    text.write_text("not a model")
    with pytest.raises(ValueError, match=f"{text}.*not an ONNX model"):
        MonoNet(text)
    other = models_dir() / "distance-paper.onnx"
    with pytest.raises(ValueError, match=f"{other}: not a rover-vision monocular depth network"):
        MonoNet(other)


def test_targets_are_inverse_axial_depth_of_each_cameras_model(drop):
    from roverpipeline.training.mono_data import (
        drop_examples,
        drop_models,
        inverse_axial_depth,
        resize_valid,
        side_of,
    )

    assert side_of("ch3_nav_ncl_x") == "left" and side_of("ch3_nav_ncr_x") == "right"
    with pytest.raises(ValueError, match="neither"):
        side_of("ch3_tmc_x")
    values = np.full((4, 4), np.nan, np.float32)
    values[:, :2] = 2.0
    values[0:2, 2] = (4.0, 6.0)  # half of the top right block: the mean of those two
    values[2, 2] = 9.0  # a quarter of the bottom right one: too little
    assert np.array_equal(
        resize_valid(values, 2), np.array([[2, 5], [2, np.nan]], np.float32), equal_nan=True
    )
    models = drop_models(drop)
    ranges = np.full((256, 256), 5.0, np.float32)
    ranges[0, 0] = np.nan
    inverse = inverse_axial_depth(ranges, models["left"])
    assert np.isnan(inverse[0, 0]) and np.nanmax(inverse) < 1 / 5 * 1.2
    centre = np.rint(models["left"].project(models["left"].center + 5 * models["left"].unit_axis))
    col, row = centre.astype(int).ravel()[:2]
    assert inverse[row, col] == pytest.approx(0.2, rel=1e-3)  # on the axis: 1 / range
    examples = drop_examples(drop, 64)
    assert len(examples) == 2  # the left and the right image: both have a truth frame
    assert {side_of(p) for p in examples.product_ids} == {"left", "right"}
    assert examples.images.shape == (2, 64, 64) and examples.images.dtype == np.uint8
    finite = np.isfinite(examples.inverse)
    assert finite.mean() > 0.5 and (examples.inverse[finite] > 0).all()
    assert np.array_equal(finite, np.isfinite(examples.ranges))


@pytest.mark.slow
def test_a_few_training_steps_export_a_model_the_core_runs(drop, tmp_path):
    pytest.importorskip("torch")
    import torch

    from roverpipeline.training.mono_data import drop_examples
    from roverpipeline.training.onnx_export import export_onnx
    from roverpipeline.training.train_mono import MonoConfig, MonoDepthNet, train

    examples = drop_examples(drop, 64)
    conf = MonoConfig(input_size=64, widths=(4, 8, 16), batch=2, epochs=5, threads=1)
    result = train(conf, examples, examples, tmp_path / "mono.onnx", "two frames", max_steps=2)
    assert result.onnx.is_file() and result.epochs == 2 and len(result.history) == 2
    net = MonoNet(result.onnx)
    assert net.input_size == 64 and net.metadata["training_set"] == "two frames"
    out = net.predict(np.zeros((100, 120), np.uint8))
    assert out.shape == (100, 120) and np.isfinite(out).all()
    # the graph computes what the torch model does
    torch.manual_seed(0)
    model = MonoDepthNet(64, (4, 8, 16)).eval()
    metadata = {"rover_vision.model": "mono-depth", "input_size": "64"}
    export_onnx(
        model,
        torch.zeros(1, 1, 64, 64),
        tmp_path / "same.onnx",
        ("image", "inverse_depth"),
        "batch",
        metadata,
    )
    image = examples.images[0]
    with torch.inference_mode():
        expected = model(torch.from_numpy(image.astype(np.float32) / 255)[None, None])[0, 0]
    assert np.allclose(MonoNet(tmp_path / "same.onnx").predict(image), expected.numpy(), atol=1e-4)
