"""Tables to Parquet bytes and back, with the schema stamp checked on the way in.

Files are encoded in memory so their sha256 is known before they are named (names are
content-addressed) and so each one can be written in a single request.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.parquet as pq

from roverpipeline.schemas import SchemaSpec
from roverpipeline.schemas.spec import check_file_schema


@dataclass(frozen=True)
class Encoded:
    """A table as Parquet bytes, with the numbers a manifest records about it."""

    data: bytes
    rows: int
    sha256: str


def encode(table: pa.Table, spec: SchemaSpec) -> Encoded:
    """Parquet bytes of `table` conformed to `spec`, stamped with its name and version."""
    conformed = spec.conform(table)
    sink = pa.BufferOutputStream()
    pq.write_table(conformed, sink, compression="zstd")
    data = sink.getvalue().to_pybytes()
    return Encoded(data, conformed.num_rows, hashlib.sha256(data).hexdigest())


def decode(
    source: pa.NativeFile,
    name: str,
    expected: str | None = None,
    columns: Sequence[str] | None = None,
) -> pa.Table:
    """Read a Parquet file after checking its stamp; `name` identifies it in errors. A file
    of an older version its schema still reads comes back as the current version.

    Only the footer and the requested columns are read, so a projection that leaves out
    a binary column (ONNX bytes, PNG images) does not fetch it.
    """
    parquet = pq.ParquetFile(source)
    spec, version = check_file_schema(parquet.schema_arrow, name, expected)
    held = parquet.schema_arrow.names
    wanted = (
        None if columns is None else [c for c in columns if c in held or c not in spec.schema.names]
    )
    table = parquet.read(columns=wanted)
    return spec.upgrade(table, version, columns)
