"""The manifest: the one-row Parquet file whose arrival commits an artifact.

It lists every data file with its size, row count and sha256, and records how the
artifact was made (stage and code versions, parameters, input keys), so a reader needs
nothing but the manifest to find, check and explain the data.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime

import pyarrow as pa

from roverpipeline.schemas.refs import ArtifactRef
from roverpipeline.schemas.spec import SchemaError, SchemaSpec, register


def _strings() -> pa.DataType:
    return pa.list_(pa.field("item", pa.string(), nullable=False))


FILE_ENTRY = pa.struct(
    [
        pa.field("path", pa.string(), nullable=False),
        pa.field("rows", pa.int64(), nullable=False),
        pa.field("bytes", pa.int64(), nullable=False),
        pa.field("sha256", pa.string(), nullable=False),
    ]
)

MANIFEST = register(
    SchemaSpec(
        "manifest",
        1,
        pa.schema(
            [
                pa.field("stage", pa.string(), nullable=False),
                pa.field("key", pa.string(), nullable=False),
                pa.field("schema_name", pa.string(), nullable=False),
                pa.field("schema_version", pa.int32(), nullable=False),
                pa.field("stage_version", pa.int32(), nullable=False),
                pa.field("code_version", pa.string(), nullable=False),
                pa.field("params", pa.string(), nullable=False),
                pa.field("inputs", _strings(), nullable=False),
                pa.field("partition_by", _strings(), nullable=False),
                pa.field("created", pa.timestamp("us", tz="UTC"), nullable=False),
                pa.field(
                    "files", pa.list_(pa.field("item", FILE_ENTRY, nullable=False)), nullable=False
                ),
            ]
        ),
    )
)


@dataclass(frozen=True)
class FileEntry:
    """One data file of an artifact; `path` is relative to the store root."""

    path: str
    rows: int
    bytes: int
    sha256: str


@dataclass(frozen=True)
class Manifest:
    """What a committed artifact is, how it was made, and which files hold it."""

    stage: str
    key: str
    schema_name: str
    schema_version: int
    stage_version: int
    code_version: str
    params: str
    inputs: tuple[str, ...]
    partition_by: tuple[str, ...]
    created: datetime
    files: tuple[FileEntry, ...]

    @property
    def rows(self) -> int:
        """Rows over all data files."""
        return sum(entry.rows for entry in self.files)

    def ref(self) -> ArtifactRef:
        """The reference tasks pass on for this artifact."""
        return ArtifactRef(self.stage, self.key, self.schema_name, self.schema_version, self.rows)

    def to_table(self) -> pa.Table:
        """The one-row table written as `_manifest.parquet`."""
        row = {name: getattr(self, name) for name in MANIFEST.schema.names}
        row["inputs"] = list(self.inputs)
        row["partition_by"] = list(self.partition_by)
        row["files"] = [vars(entry) for entry in self.files]
        return pa.Table.from_pylist([row], schema=MANIFEST.stamped_schema)

    @classmethod
    def from_table(cls, table: pa.Table, source: str) -> Manifest:
        """The manifest held in `table`, read from `source` (named in errors)."""
        if table.num_rows != 1:
            raise SchemaError(f"{source}: a manifest has one row, this one has {table.num_rows}")
        row = table.to_pylist()[0]
        return cls(
            **{
                **row,
                "inputs": tuple(row["inputs"]),
                "partition_by": tuple(row["partition_by"]),
                "files": tuple(FileEntry(**entry) for entry in row["files"]),
            }
        )
