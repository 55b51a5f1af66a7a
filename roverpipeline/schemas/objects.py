"""`matches`, `match_rejections` and `objects`: stages 4 and 5, from keypoints to distances."""

from __future__ import annotations

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

_PARTITIONS = [
    ("mission", pa.string()),
    ("instrument", pa.string()),
    ("acquisition_date", pa.string()),
]

MATCHES = register(
    SchemaSpec(
        "matches",
        1,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("object", pa.int32()),  # index of the object within its pair
                ("left_detection", pa.int32()),  # `detection` of the left image's box
                ("right_detection", pa.int32()),
                ("x_left", pa.float64()),  # JPL pixels: (0, 0) is the upper-left pixel's centre
                ("y_left", pa.float64()),
                ("x_right", pa.float64()),
                ("y_right", pa.float64()),
                *_PARTITIONS,
            ]
        ),
    )
)

MATCH_REJECTIONS = register(
    SchemaSpec(
        "match_rejections",
        1,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("reason", pa.string()),  # rovervision.match.REASONS
                ("objects", pa.int32()),
                *_PARTITIONS,
            ]
        ),
    )
)

OBJECTS = register(
    SchemaSpec(
        "objects",
        1,
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("object", pa.int32()),
                ("class", pa.string()),
                ("score", pa.float32()),
                ("left_x0", pa.float32()),
                ("left_y0", pa.float32()),
                ("left_x1", pa.float32()),
                ("left_y1", pa.float32()),
                ("right_x0", pa.float32()),
                ("right_y0", pa.float32()),
                ("right_x1", pa.float32()),
                ("right_y1", pa.float32()),
                ("n_keypoints", pa.int32()),
                ("range_m", pa.float64()),  # median distance from the left camera centre
                ("range_q25_m", pa.float64()),
                ("range_q75_m", pa.float64()),
                ("x_m", pa.float64()),  # median point, rig frame
                ("y_m", pa.float64()),
                ("z_m", pa.float64()),
                ("miss_m", pa.float64()),  # median ray miss distance (null for the network)
                ("method", pa.string()),  # cahv | network
                ("model_sha256", pa.string()),  # the distance network's (null for cahv)
                ("beyond_training", pa.bool_()),  # the network never saw this distance
                ("detector_sha256", pa.string()),
                ("rig_id", pa.string()),
                *_PARTITIONS,
            ]
        ),
    )
)

TRAINING_SET = register(
    SchemaSpec(
        "training_set",
        2,  # 2: the jump in true range through a keypoint's cell, not the spread of its 4 pixels
        pa.schema(
            [
                ("pair_id", pa.string()),
                ("split", pa.string()),  # train | val | test, by pair
                ("rig_id", pa.string()),
                ("x_left", pa.float64()),
                ("y_left", pa.float64()),
                ("x_right", pa.float64()),
                ("y_right", pa.float64()),
                ("x_m", pa.float64()),  # CAHV least-squares label, rig frame
                ("y_m", pa.float64()),
                ("z_m", pa.float64()),
                ("range_m", pa.float64()),  # from the left camera centre
                ("miss_m", pa.float64()),
                ("truth_x_m", pa.float64()),  # synthetic drops only: for evaluation, never training
                ("truth_y_m", pa.float64()),
                ("truth_z_m", pa.float64()),
                ("truth_jump_m", pa.float64()),  # range step through its cell, off its sides
                *_PARTITIONS,
            ]
        ),
    )
)
