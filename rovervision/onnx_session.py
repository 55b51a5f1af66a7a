"""Opening a shipped ONNX model with onnxruntime on the CPU, one way for every model."""

from __future__ import annotations

import hashlib
from pathlib import Path

import onnxruntime as ort


def open_session(path: Path, threads: int, what: str) -> ort.InferenceSession:
    """An onnxruntime session on `threads` intra-op threads; errors name the file."""
    if not path.is_file():
        raise FileNotFoundError(f"{what} {path} does not exist")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as err:  # noqa: BLE001 - onnxruntime's errors derive from Exception only
        raise ValueError(f"{path}: onnxruntime cannot load it: {err}") from None


def file_sha256(path: Path) -> str:
    """The sha256 of a file: a model's identity in every table it produces."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
