"""`drop_files`: one row per file of an ingested drop, saying what became of it."""

from __future__ import annotations

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

DROP_FILES = register(
    SchemaSpec(
        "drop_files",
        1,
        pa.schema(
            [
                pa.field("path", pa.string(), nullable=False),  # the file's URI
                # ingested, known (delivered before, unchanged), quarantined or ignored
                pa.field("outcome", pa.string(), nullable=False),
                pa.field("reason", pa.string(), nullable=False),  # the code or why ignored
            ]
        ),
    )
)
