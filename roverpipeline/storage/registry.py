"""The model registry: ONNX models stored as data, one Parquet file per model.

A model lives at ``models/<rig_id>/<sha256>.parquet`` (schema `model_registry`), its
bytes in a binary column beside its card and metrics, so it is found by the rig it was
trained for and identified by what it is. Registering the same bytes again is a no-op;
reading checks the bytes against their sha256.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping
from datetime import datetime, timezone
from typing import Any

import pyarrow as pa

from roverpipeline.schemas import MODEL_CURRENT, MODEL_REGISTRY, ModelInfo, RegisteredModel
from roverpipeline.storage import layout
from roverpipeline.storage.errors import IntegrityError
from roverpipeline.storage.store import ArtifactStore
from rovervision import __version__

_SHA256 = re.compile(r"[0-9a-f]{64}")
_INFO_COLUMNS = [name for name in MODEL_REGISTRY.schema.names if name != "onnx"]


def _metrics(metrics: Mapping[str, Any]) -> dict[str, float]:
    checked = {}
    for name, value in metrics.items():
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not isinstance(name, str) or not number:
            raise TypeError(f"metrics must map str to float, got {name!r}: {value!r}")
        checked[name] = float(value)
    return checked


def _info(row: dict[str, Any]) -> dict[str, Any]:
    return {**row, "metrics": dict(row["metrics"])}


class ModelRegistry:
    """Registered models in one store, by camera rig and sha256."""

    def __init__(self, store: ArtifactStore) -> None:
        self.store = store

    @staticmethod
    def _path(rig_id: str, sha256: str) -> str:
        return f"{layout.MODELS}/{layout.check_segment(rig_id, 'rig id')}/{sha256}.parquet"

    def register(
        self,
        onnx: bytes,
        *,
        name: str,
        rig_id: str,
        card: str,
        metrics: Mapping[str, float],
        code_version: str = __version__,
    ) -> str:
        """Store the model for `rig_id`; returns its sha256. Same bytes again: no change.

        Registering the same bytes for the same rig with another name, card or metrics is
        refused: a registered model's description is part of it.
        """
        if not isinstance(onnx, bytes) or not onnx:
            raise TypeError("onnx must be the model file's non-empty bytes")
        if not name:
            raise ValueError("a registered model needs a name")
        sha256 = hashlib.sha256(onnx).hexdigest()
        path = self._path(rig_id, sha256)
        scores = _metrics(metrics)
        if self.store.file_exists(path):
            known = self._read_info(path)
            if (known.name, known.card, known.metrics) != (name, card, scores):
                raise ValueError(
                    f"{self.store.describe(path)}: model {sha256} is registered as "
                    f"{known.name!r} with another card or metrics; register changed bytes instead"
                )
            return sha256
        row = {
            "sha256": sha256,
            "name": name,
            "rig_id": rig_id,
            "card": card,
            "metrics": list(scores.items()),
            "code_version": code_version,
            "created": datetime.now(timezone.utc),
            "onnx_bytes": len(onnx),
            "onnx": onnx,
        }
        self.store.put_file(
            path, pa.Table.from_pylist([row], schema=MODEL_REGISTRY.schema), MODEL_REGISTRY
        )
        return sha256

    def _read_info(self, path: str) -> ModelInfo:
        table = self.store.read_file(path, MODEL_REGISTRY.name, columns=_INFO_COLUMNS)
        return ModelInfo(**_info(table.to_pylist()[0]))

    def _paths(self, rig_id: str | None) -> list[str]:
        if rig_id is None:
            return self.store.list_files(layout.MODELS)
        return self.store.list_files(f"{layout.MODELS}/{layout.check_segment(rig_id, 'rig id')}")

    def get(self, sha256: str, rig_id: str | None = None) -> RegisteredModel:
        """The model with these bytes' sha256 (and rig, if the same bytes serve several)."""
        if not isinstance(sha256, str) or not _SHA256.fullmatch(sha256):
            raise ValueError(f"{sha256!r} is not a lowercase hex sha256")
        paths = [path for path in self._paths(rig_id) if path.endswith(f"/{sha256}.parquet")]
        if not paths:
            where = f"rig {rig_id!r}" if rig_id else "any rig"
            raise LookupError(f"no model {sha256} registered for {where} in {self.store.uri}")
        if len(paths) > 1:
            raise LookupError(
                f"model {sha256} is registered for several rigs ({', '.join(paths)}); pass rig_id"
            )
        table = self.store.read_file(paths[0], MODEL_REGISTRY.name)
        model = RegisteredModel(**_info(table.to_pylist()[0]))
        actual = hashlib.sha256(model.onnx).hexdigest()
        if actual != sha256 or model.sha256 != sha256 or len(model.onnx) != model.onnx_bytes:
            raise IntegrityError(
                f"{self.store.describe(paths[0])}: ONNX bytes hash to {actual}, expected {sha256}"
            )
        return model

    def list_models(self, rig_id: str | None = None) -> list[ModelInfo]:
        """Every registered model (of one rig, if given), oldest first, without the bytes."""
        infos = [self._read_info(path) for path in self._paths(rig_id)]
        return sorted(infos, key=lambda info: (info.created, info.rig_id, info.sha256))

    def _current_path(self, rig_id: str, name: str) -> str:
        rig = layout.check_segment(rig_id, "rig id")
        return f"{layout.CURRENT}/{rig}/{layout.check_segment(name, 'model name')}.parquet"

    def current(self, rig_id: str, name: str) -> dict[str, Any] | None:
        """The promotion record of the model named `name` serving `rig_id`, or None."""
        path = self._current_path(rig_id, name)
        if not self.store.file_exists(path):
            return None
        return self.store.read_file(path, MODEL_CURRENT.name).to_pylist()[0]

    def promote_if_better(
        self,
        sha256: str,
        rig_id: str,
        name: str,
        metric: str,
        value: float,
        current_value: float | None,
    ) -> bool:
        """The promotion gate: make `sha256` the current `name` for `rig_id` if there is none,
        or if `value` beats the current model's `current_value` (both scored by the caller
        on the same held-out split; lower is better). Returns whether it was promoted."""
        self.get(sha256, rig_id)  # only a registered, intact model can serve
        known = self.current(rig_id, name)
        if known is not None:
            if known["sha256"] == sha256:
                return False
            if current_value is None:
                raise ValueError(f"score the current {name} ({known['sha256']}) on the same split")
            if not value < current_value:
                return False
        row = {
            "rig_id": rig_id,
            "name": name,
            "sha256": sha256,
            "metric": metric,
            "value": float(value),
            "previous": known["sha256"] if known else None,
            "promoted": datetime.now(timezone.utc),
        }
        self.store.put_file(
            self._current_path(rig_id, name),
            pa.Table.from_pylist([row], schema=MODEL_CURRENT.schema),
            MODEL_CURRENT,
        )
        return True
