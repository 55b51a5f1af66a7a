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


def open_model(
    path: Path, threads: int, kind: str, what: str, hint: str = ""
) -> tuple[ort.InferenceSession, dict[str, str]]:
    """A session on a rover-vision model and its metadata, refused in one line naming the file
    unless its `rover_vision.model` is `kind`; `hint` ends that refusal (how to make one)."""
    try:
        session = open_session(path, threads, what)
    except ValueError as err:  # onnxruntime's reasons run over several lines: the first
        first = str(err).splitlines()[0] if str(err) else ""
        raise ValueError(f"{first} (not an ONNX model?)") from None
    meta = dict(session.get_modelmeta().custom_metadata_map)
    found = meta.get("rover_vision.model")
    if found != kind:
        raise ValueError(
            f"{path}: not a {what} (rover_vision.model {found!r}, expected {kind!r}){hint}"
        )
    return session, meta


def file_sha256(path: Path) -> str:
    """The sha256 of a file: a model's identity in every table it produces."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
