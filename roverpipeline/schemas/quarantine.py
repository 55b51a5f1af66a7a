"""Quarantine rows: the record of every input a stage refused, and why.

Nothing is dropped silently: a malformed product becomes one of these rows, which
operators read instead of a traceback in the middle of a nightly run.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import datetime, timezone

import pyarrow as pa

from roverpipeline.schemas.spec import SchemaSpec, register

QUARANTINE = register(
    SchemaSpec(
        "quarantine",
        1,
        pa.schema(
            [
                pa.field("item", pa.string(), nullable=False),
                pa.field("stage", pa.string(), nullable=False),
                pa.field("code", pa.string(), nullable=False),
                pa.field("message", pa.string(), nullable=False),
                pa.field("time", pa.timestamp("us", tz="UTC"), nullable=False),
            ]
        ),
    )
)


def _now() -> datetime:
    return datetime.now(timezone.utc)


@dataclass(frozen=True)
class QuarantineEntry:
    """One refused input: what it was (`item`, e.g. a product path), where, and why.

    `code` is a short machine-readable reason (``bad_label``, ``size_mismatch``) to group
    by; `message` is the sentence an operator reads.
    """

    item: str
    stage: str
    code: str
    message: str
    time: datetime = field(default_factory=_now)


def entries_to_table(entries: Iterable[QuarantineEntry]) -> pa.Table:
    """The rows as a quarantine table, sorted so the same rows always give the same file."""
    rows = sorted(
        (vars(entry) for entry in entries),
        key=lambda row: (row["item"], row["stage"], row["code"], row["message"], row["time"]),
    )
    return pa.Table.from_pylist(rows, schema=QUARANTINE.stamped_schema)
