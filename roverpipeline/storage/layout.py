"""Where things live inside a store, relative to its root; the one place paths are built.

```
artifacts/<stage>/<key>/_manifest.parquet        commits the artifact (written last)
artifacts/<stage>/<key>/data/[<col>=<value>/...]part-<sha16>.parquet
quarantine/part-<sha16>.parquet
models/<rig_id>/<sha256>.parquet
current/<rig_id>/<model name>.parquet            which registered model serves the rig
claims/writers/<holder>.json                      what a writer at work owns (storage.claims)
claims/sweeps/<holder>                            a sweep (storage.gc) deleting now
.../.<name>.<32 hex>.tmp                          a local write before its rename
```
Every name that comes from a caller is checked to be one plain path segment, so a
stage, key or rig id read from a JSON ref can never point outside the store.
"""

from __future__ import annotations

import re
import uuid
from collections.abc import Sequence
from datetime import date
from typing import Any
from urllib.parse import quote

ARTIFACTS = "artifacts"
QUARANTINE = "quarantine"
MODELS = "models"
CURRENT = "current"
CLAIMS = "claims"
MANIFEST_NAME = "_manifest.parquet"
IMAGE_PARTITIONS = ("mission", "instrument", "acquisition_date")
"""How image-derived tables are partitioned; the columns stay inside the files too."""

_SEGMENT = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
_TEMPORARY = re.compile(r"\..+\.[0-9a-f]{32}\.tmp")


def check_segment(value: str, what: str) -> str:
    """`value`, if it is a safe single path segment; ValueError naming `what` otherwise."""
    if not isinstance(value, str) or not _SEGMENT.fullmatch(value):
        raise ValueError(f"{what} {value!r} must match {_SEGMENT.pattern} (one path segment)")
    return value


def artifact_dir(stage: str, key: str) -> str:
    return f"{ARTIFACTS}/{check_segment(stage, 'stage')}/{check_segment(key, 'artifact key')}"


def manifest_path(stage: str, key: str) -> str:
    return f"{artifact_dir(stage, key)}/{MANIFEST_NAME}"


def data_dir(stage: str, key: str) -> str:
    return f"{artifact_dir(stage, key)}/data"


def is_data_file(path: str) -> bool:
    """Whether `path` is under an artifact's data folder, where only its manifest's files
    belong."""
    parts = path.split("/")
    return len(parts) > 4 and parts[0] == ARTIFACTS and parts[3] == "data"


def temporary_name(name: str) -> str:
    """A hidden, unique sibling name to write `name` under before renaming it."""
    return f".{name}.{uuid.uuid4().hex}.tmp"


def is_temporary(name: str) -> bool:
    """Whether a file name is one `temporary_name` makes."""
    return _TEMPORARY.fullmatch(name) is not None


def content_name(sha256: str) -> str:
    """The file name of a data file, from the sha256 of its bytes."""
    return f"part-{sha256[:16]}.parquet"


def _partition_text(column: str, value: Any) -> str:
    if value is None:
        raise ValueError(f"partition column {column!r} has a null value; fill it before writing")
    text = value.isoformat() if isinstance(value, date) else str(value)
    if not text:
        raise ValueError(f"partition column {column!r} has an empty value")
    return quote(text, safe="")


def partition_dir(columns: Sequence[str], values: Sequence[Any]) -> str:
    """Hive-style folders, `col=value/...`, values URI-encoded as pyarrow and DuckDB expect."""
    return "/".join(
        f"{column}={_partition_text(column, value)}" for column, value in zip(columns, values)
    )
