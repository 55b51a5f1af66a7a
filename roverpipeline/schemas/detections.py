"""`detections`: the objects the detector found, one row per box per image of a pair."""

from __future__ import annotations

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

DETECTIONS = register(
    SchemaSpec(
        "detections",
        1,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("side", pa.string()),
                ("product_id", pa.string()),
                ("version", pa.int32()),
                ("detection", pa.int32()),  # index within its image, by falling score
                ("class", pa.string()),
                ("score", pa.float32()),
                ("x0", pa.float32()),
                ("y0", pa.float32()),
                ("x1", pa.float32()),
                ("y1", pa.float32()),
                ("model_sha256", pa.string()),
                ("mission", pa.string()),
                ("instrument", pa.string()),
                ("acquisition_date", pa.string()),
            ]
        ),
    )
)
