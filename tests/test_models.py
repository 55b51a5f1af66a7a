"""Every shipped model is a readable ONNX file with a card that names its sha256."""

from __future__ import annotations

import ast
import hashlib
from pathlib import Path

import pytest

MODELS = Path(__file__).resolve().parents[1] / "models"
onnx = pytest.importorskip("onnx", reason="reading ONNX files needs the [train] extra here")


@pytest.mark.parametrize("path", sorted(MODELS.glob("*.onnx")), ids=lambda p: p.name)
def test_shipped_model_is_valid_and_carded(path):
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    card = path.with_suffix(".md")
    assert card.is_file(), f"{path.name} has no model card"
    assert hashlib.sha256(path.read_bytes()).hexdigest() in card.read_text()
    assert path.stat().st_size < 50e6
    metadata = {p.key: p.value for p in model.metadata_props}
    if path.name.startswith("detector-"):
        assert ast.literal_eval(metadata["names"]) == {0: "crater", 1: "rock", 2: "artifact"}
        assert ast.literal_eval(metadata["imgsz"]) == [480, 480]
