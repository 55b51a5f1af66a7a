"""`depth`: per left frame, dense range maps (the fusion and each source) as raw arrays.

Each map is stored losslessly as little-endian raw bytes, row-major (height, width):
`range_m` and `error_m` float32 metres (NaN where no range), `source` uint8 codes of
`rovervision.depth.maps` (0 none, 1 stereo, 2 mono, 3 depth-anything). A monocular source's
row also holds its raw output (`relative`: relative inverse depth, float32) and its
alignment to metric; rows of other maps leave those null.
"""

from __future__ import annotations

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

DEPTH = register(
    SchemaSpec(
        "depth",
        1,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("product_id", pa.string()),  # the left product whose pixels the maps cover
                ("version", pa.int32()),
                ("map", pa.string()),  # "fused", "stereo" or the monocular source's name
                ("width", pa.int32()),
                ("height", pa.int32()),
                ("range_m", pa.binary()),
                ("error_m", pa.binary()),
                ("source", pa.binary()),
                ("relative", pa.binary()),
                ("valid_share", pa.float64()),  # share of the frame's pixels with a range
                ("align_ok", pa.bool_()),
                ("align_scale", pa.float64()),
                ("align_shift", pa.float64()),
                ("align_points", pa.int32()),
                ("align_inliers", pa.int32()),
                ("align_residual", pa.float64()),
                ("align_reason", pa.string()),
                ("model_sha256", pa.string()),  # the monocular model's, where one was used
                ("mission", pa.string()),
                ("instrument", pa.string()),
                ("acquisition_date", pa.string()),
            ]
        ),
    )
)
