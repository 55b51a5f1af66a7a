"""Adapting the monocular network to real frames: the shipped file loads into a network that
computes what it computes, and a real pair's targets are its confident stereo pixels only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

PAIRS = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "m2020_navcam_pairs"


def test_the_shipped_file_loads_into_a_network_that_computes_the_same():
    torch = pytest.importorskip("torch")
    import onnxruntime

    from roverpipeline.training.adapt_mono import shipped_network
    from roverpipeline.training.train_mono import MonoConfig
    from rovervision.depth.mono_net import shipped_path

    net = shipped_network(shipped_path(), MonoConfig()).eval()
    image = np.random.default_rng(0).uniform(0, 1, (1, 1, 384, 384)).astype(np.float32)
    session = onnxruntime.InferenceSession(str(shipped_path()))
    expected = session.run(None, {session.get_inputs()[0].name: image})[0]
    with torch.inference_mode():
        found = net(torch.from_numpy(image)).numpy()
    np.testing.assert_allclose(found, expected, atol=1e-5)


def test_a_real_pair_gives_its_confident_stereo_pixels_as_targets():
    pytest.importorskip("torch")
    folder = PAIRS / "sol0718_0730679543_043"
    if not folder.is_dir():
        pytest.skip("the real Mars 2020 pairs are in the project's shared folder, absent here")
    from roverpipeline.training.adapt_mono import real_examples

    examples = real_examples([folder], 96)
    assert examples.product_ids == (folder.name,)
    assert examples.images.shape == (1, 96, 96) and examples.images.dtype == np.uint8
    finite = np.isfinite(examples.inverse)
    assert np.array_equal(finite, np.isfinite(examples.ranges))
    assert 0.3 < finite.mean() < 0.95  # the ground near and mid-field, never the whole frame
    ranges = examples.ranges[finite]
    assert ranges.min() > 1.0 and ranges.max() < 60.0  # measured 3.3 to 49.6 m
