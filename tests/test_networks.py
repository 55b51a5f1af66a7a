"""Registry models copied to local files for onnxruntime: named by sha256, never half-written."""

from __future__ import annotations

import hashlib

from roverpipeline.tasks.networks import cached_model_file


def test_a_model_is_written_once_and_rewritten_if_damaged(tmp_path):
    onnx = b"model bytes" * 100
    sha = hashlib.sha256(onnx).hexdigest()
    path = cached_model_file(sha, onnx, tmp_path)
    assert path == tmp_path / f"{sha}.onnx" and path.read_bytes() == onnx
    stamp = path.stat().st_mtime_ns
    assert cached_model_file(sha, onnx, tmp_path) == path and path.stat().st_mtime_ns == stamp
    path.write_bytes(onnx[:50])  # a copy cut short (a full disk, a killed writer)
    assert cached_model_file(sha, onnx, tmp_path).read_bytes() == onnx
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no partial files left
