"""`products` and `pairs`: what ingest records of every archive product and stereo pair."""

from __future__ import annotations

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

_UTC = pa.timestamp("us", tz="UTC")
_PARTITIONS = [
    ("mission", pa.string()),
    ("instrument", pa.string()),
    ("acquisition_date", pa.string()),
]

PRODUCTS = register(
    SchemaSpec(
        "products",
        3,
        pa.schema(
            [
                ("product_id", pa.string()),
                ("lid", pa.string()),
                ("drop_id", pa.string()),
                ("source_uri", pa.string()),
                ("label_uri", pa.string()),
                ("sha256_image", pa.string()),
                ("sha256_label", pa.string()),
                ("camera", pa.string()),
                ("processing", pa.string()),
                ("start_time", _UTC),
                ("station", pa.string()),
                ("mobility_id", pa.int32()),
                ("width", pa.int32()),
                ("height", pa.int32()),
                ("bit_depth", pa.int8()),
                ("rig_id", pa.string()),
                ("gain", pa.float64()),
                ("integration_ms", pa.float64()),
                ("roll_deg", pa.float64()),
                ("pitch_deg", pa.float64()),
                ("status", pa.string()),
                ("version", pa.int32()),
                # the label's own camera model (JPL text, metres), so a product that pairs in a
                # later drop is triangulated with it; null where the drop's rig calibration applies
                ("camera_model", pa.string()),
                # the frame geometry of a Mars 2020 feed product (x, y, w, h on the sensor,
                # binning, "Full" or "Thumbnail"), so a tile that pairs in a later drop pairs
                # with its own frame's tile; null where the label gives none
                ("subframe_rect", pa.list_(pa.int32(), 4)),
                ("scale_factor", pa.float64()),
                ("sample_type", pa.string()),
                *_PARTITIONS,
            ]
        ),
        added=((2, ("camera_model",)), (3, ("subframe_rect", "scale_factor", "sample_type"))),
    )
)

PAIRS = register(
    SchemaSpec(
        "pairs",
        2,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("left_product_id", pa.string()),
                ("right_product_id", pa.string()),
                ("left_version", pa.int32()),
                ("right_version", pa.int32()),
                ("left_time", _UTC),
                ("right_time", _UTC),
                ("delay_s", pa.float64()),
                ("mobility_id", pa.int32()),
                ("station", pa.string()),
                ("processing", pa.string()),
                ("rig_id", pa.string()),
                ("left_model", pa.string()),  # JPL text, metres: what stages 4-5 triangulate with
                ("right_model", pa.string()),
                *_PARTITIONS,
            ]
        ),
    )
)
