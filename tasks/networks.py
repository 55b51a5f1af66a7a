"""Which distance network serves a rig: the store's current one (promoted by the training
flow's gate), else a shipped one trained for that rig, else none (CAHV is used). The
physics-informed variant is preferred where both exist: it is the more accurate."""

from __future__ import annotations

import tempfile
from pathlib import Path

from rovervision.distance_net import NETWORK_PREFERENCE, DistanceNetwork, shipped_network
from storage import ArtifactStore, ModelRegistry


def _cached(sha256: str, onnx: bytes) -> Path:
    folder = Path(tempfile.gettempdir()) / "rover-vision-models"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{sha256}.onnx"
    if not path.exists():
        partial = path.with_suffix(".partial")
        partial.write_bytes(onnx)
        partial.replace(path)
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
            return DistanceNetwork(_cached(model.sha256, model.onnx))
    return shipped_network(rig_id)
