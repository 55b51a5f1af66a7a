"""Registered models: ONNX bytes with their card and scores, tied to one camera rig.

A model is identified by the sha256 of its ONNX bytes and belongs to the rig (the hash
of the two camera models) it was trained for, so a distance network is never served
for cameras it has not seen.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

MODEL_REGISTRY = register(
    SchemaSpec(
        "model_registry",
        1,
        pa.schema(
            [
                pa.field("sha256", pa.string(), nullable=False),
                pa.field("name", pa.string(), nullable=False),
                pa.field("rig_id", pa.string(), nullable=False),
                pa.field("card", pa.string(), nullable=False),
                pa.field("metrics", pa.map_(pa.string(), pa.float64()), nullable=False),
                pa.field("code_version", pa.string(), nullable=False),
                pa.field("created", pa.timestamp("us", tz="UTC"), nullable=False),
                pa.field("onnx_bytes", pa.int64(), nullable=False),
                pa.field("onnx", pa.binary(), nullable=False),
            ]
        ),
    )
)


@dataclass(frozen=True)
class ModelInfo:
    """Everything about a registered model except its bytes (cheap to list)."""

    sha256: str
    name: str
    rig_id: str
    card: str
    metrics: dict[str, float]
    code_version: str
    created: datetime
    onnx_bytes: int


@dataclass(frozen=True)
class RegisteredModel(ModelInfo):
    """A registered model with its ONNX bytes, ready for onnxruntime."""

    onnx: bytes


MODEL_CURRENT = register(
    SchemaSpec(
        "model_current",
        1,
        pa.schema(
            [
                pa.field("rig_id", pa.string(), nullable=False),
                pa.field("name", pa.string(), nullable=False),
                pa.field("sha256", pa.string(), nullable=False),
                pa.field("metric", pa.string(), nullable=False),  # what the gate compared
                pa.field("value", pa.float64(), nullable=False),  # lower is better
                pa.field("previous", pa.string()),  # the model it replaced
                pa.field("promoted", pa.timestamp("us", tz="UTC"), nullable=False),
            ]
        ),
    )
)
