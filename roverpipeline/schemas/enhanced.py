"""`enhanced`: the CLAHE-enhanced images of each pair, raw pixels in a binary column.

`pixels` holds the image's samples row by row (height x width), unsigned, little-endian,
`bit_depth` bits each (8 or 16), as CLAHE gave them. The column is compressed by the file's
zstd: on 1024x1024 NavCam frames that keeps about 0.73 of the raw size (PNG keeps 0.59) and
takes under half of PNG's time to write and to read back. Readers take the pixels as they
are, with no image format to decode (tasks.readers.decode_image).
"""

from __future__ import annotations

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

ENHANCED = register(
    SchemaSpec(
        "enhanced",
        2,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("side", pa.string()),
                ("product_id", pa.string()),
                ("version", pa.int32()),
                ("width", pa.int32()),
                ("height", pa.int32()),
                ("bit_depth", pa.int8()),
                ("clip_limit", pa.float64()),
                ("tiles_x", pa.int32()),
                ("tiles_y", pa.int32()),
                ("pixels", pa.binary()),
                ("mission", pa.string()),
                ("instrument", pa.string()),
                ("acquisition_date", pa.string()),
            ]
        ),
    )
)
