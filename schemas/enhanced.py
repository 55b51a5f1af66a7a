"""`enhanced`: the CLAHE-enhanced images of each pair, PNG bytes in a binary column."""

from __future__ import annotations

import pyarrow as pa

from schemas.spec import SchemaSpec, register

ENHANCED = register(
    SchemaSpec(
        "enhanced",
        1,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("side", pa.string()),
                ("product_id", pa.string()),
                ("version", pa.int32()),
                ("width", pa.int32()),
                ("height", pa.int32()),
                ("clip_limit", pa.float64()),
                ("tiles_x", pa.int32()),
                ("tiles_y", pa.int32()),
                ("png", pa.binary()),
                ("mission", pa.string()),
                ("instrument", pa.string()),
                ("acquisition_date", pa.string()),
            ]
        ),
    )
)
