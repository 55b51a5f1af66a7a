"""The landing-site reconstruction's artifacts: where each frame stood, the site's sparse
and fused points, its terrain layers, the checks that say how far to trust them, and the
files exported for the site's users.

Positions are metres in the site frame: local level (z up), origin at the rover origin of
the site's first placed frame. Clouds and meshes are stored as the binary PLY files the
reconstruct command writes out (float32 fields), so what is exported is what was checked.
"""

from __future__ import annotations

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

POSES = register(
    SchemaSpec(
        "poses",
        1,
        pa.schema(
            [
                ("site_id", pa.string()),
                ("pair_id", pa.string()),
                ("left_product_id", pa.string()),
                ("left_version", pa.int32()),
                ("method", pa.string()),  # "sfm" or "truth"
                ("registered", pa.bool_()),  # placed; False: the frame has no pose
                ("site_from_rover", pa.list_(pa.float64(), 9)),  # row-major rotation
                ("x", pa.float64()),  # the rover origin in the site frame
                ("y", pa.float64()),
                ("z", pa.float64()),
                ("site_ok", pa.bool_()),  # every placement check of the site passed
                ("site_reason", pa.string()),  # why not, when not
            ]
        ),
    )
)

SITE_POINTS = register(
    SchemaSpec(
        "site_points",
        1,
        pa.schema(
            [
                ("site_id", pa.string()),
                ("x", pa.float64()),
                ("y", pa.float64()),
                ("z", pa.float64()),
                ("error_px", pa.float64()),  # mean reprojection error of its track
            ]
        ),
    )
)

SITE_MODELS = register(
    SchemaSpec(
        "site_models",
        1,
        pa.schema(
            [
                ("site_id", pa.string()),
                ("kind", pa.string()),  # "cloud" or "mesh"
                ("ply", pa.large_binary()),
                ("count", pa.int64()),  # points of a cloud, triangles of a mesh
                ("n_frames", pa.int32()),
            ]
        ),
    )
)

TERRAIN = register(
    SchemaSpec(
        "terrain",
        1,
        pa.schema(
            [
                ("site_id", pa.string()),
                ("layer", pa.string()),  # height, height_sigma, count, ... (tasks/terrain.py)
                ("dtype", pa.string()),  # numpy dtype of `data`, little-endian
                ("rows", pa.int32()),
                ("cols", pa.int32()),
                ("x0", pa.float64()),  # site-frame x, y of the centre of cell (0, 0), north-up
                ("y0", pa.float64()),
                ("cell_m", pa.float64()),
                ("data", pa.large_binary()),  # row-major (rows, cols)
            ]
        ),
    )
)

CHECKS = register(
    SchemaSpec(
        "checks",
        1,
        pa.schema(
            [
                ("site_id", pa.string()),
                ("pair_id", pa.string()),  # null for a check of the whole site
                ("check", pa.string()),
                ("value", pa.float64()),  # null where it could not be measured
                ("tolerance", pa.float64()),
                ("unit", pa.string()),
                ("passed", pa.bool_()),
                ("detail", pa.string()),
            ]
        ),
    )
)

EXPORTS = register(
    SchemaSpec(
        "exports",
        1,
        pa.schema(
            [
                ("site_id", pa.string()),
                ("name", pa.string()),  # the file's name in its site's folder
                ("path", pa.string()),  # where it is: a file path or an s3:// URI
                ("bytes", pa.int64()),
                ("sha256", pa.string()),
            ]
        ),
    )
)
