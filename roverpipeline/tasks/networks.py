"""Which distance network serves a rig: the store's current one (promoted by the training
flow's gate), else a shipped one trained for that rig, else none (CAHV is used). The
physics-informed variant is preferred where both exist: it is the more accurate."""

from __future__ import annotations

import tempfile
from pathlib import Path

from roverpipeline.storage import ArtifactStore, ModelRegistry
from rovervision.distance_net import NETWORK_PREFERENCE, DistanceNetwork, shipped_network
from rovervision.onnx_session import file_sha256


def cached_model_file(sha256: str, onnx: bytes, folder: Path | None = None) -> Path:
    """The registry model as a local file for onnxruntime, named by its sha256: written
    once under a name of its own and renamed (workers beside each other may race), and
    written again if what is there is not those bytes."""
    folder = folder or Path(tempfile.gettempdir()) / "rover-vision-models"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{sha256}.onnx"
    if path.exists() and file_sha256(path) == sha256:
        return path
    with tempfile.NamedTemporaryFile(dir=folder, suffix=".partial", delete=False) as partial:
        partial.write(onnx)
    Path(partial.name).replace(path)
    return path


def network_for_rig(store: ArtifactStore, rig_id: str | None) -> DistanceNetwork | None:
    """The distance network to use for `rig_id`, or None when there is none for it."""
    if rig_id is None:
        return None
    registry = ModelRegistry(store)
    for name in NETWORK_PREFERENCE:
        record = registry.current(rig_id, name)
        if record is not None:
            model = registry.get(record["sha256"], rig_id)
            return DistanceNetwork(cached_model_file(model.sha256, model.onnx))
    return shipped_network(rig_id)
