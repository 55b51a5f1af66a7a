"""What a report reads of a run: the artifacts its flow's result names, and the store's
records of that run (its quarantine rows and its match rejections).

A flow returns its artifacts as plain ref dicts beside `counts` and `reused`; reading them
back through the store, rather than trusting anything else the result holds, makes the report
show what was committed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from roverpipeline.schemas import QUARANTINE, ArtifactRef
from roverpipeline.storage import ArtifactStore
from roverpipeline.storage.layout import check_segment

# where ingest and enhance keep the quarantine rows of one run: under the key of the
# artifact they were making (tasks/ingest.py, tasks/enhance.py)
# (stage, artifact) of the stages that write quarantine rows beside their artifact
_QUARANTINE_OF = (
    ("ingest", "products"),
    ("enhance", "enhanced"),
    ("depth", "depth"),
    ("fuse", "site_models"),
    ("place", "poses"),
)


def artifact_refs(result: Mapping[str, Any]) -> dict[str, ArtifactRef]:
    """The artifacts a flow's `result` names, by name (counts and flags left out)."""
    refs = {}
    for name, value in result.items():
        if isinstance(value, Mapping) and "stage" in value and "key" in value:
            refs[name] = ArtifactRef.from_dict(value)
    return refs


def ref(result: Mapping[str, Any], name: str) -> ArtifactRef:
    """The artifact `name` of the run; a clear error where the result has none."""
    refs = artifact_refs(result)
    if name not in refs:
        raise ValueError(
            f"the run's result names no {name!r} artifact (it names {sorted(refs) or 'none'})"
        )
    return refs[name]


def rows(
    store: ArtifactStore,
    result: Mapping[str, Any],
    name: str,
    columns: Sequence[str] | None = None,
) -> list[dict]:
    """The rows of the run's artifact `name` (only `columns`, where given)."""
    return store.read_table(ref(result, name), columns=columns).to_pylist()


def quarantine_rows(store: ArtifactStore, result: Mapping[str, Any]) -> list[dict]:
    """The quarantine rows this run's stages wrote (item, stage, code, message), in stage
    order, then by item."""
    found = []
    refs = artifact_refs(result)
    for stage, artifact in _QUARANTINE_OF:
        if artifact not in refs:
            continue
        path = f"quarantine/{stage}/{check_segment(refs[artifact].key, 'artifact key')}.parquet"
        if store.file_exists(path):
            found += sorted(
                store.read_file(path, QUARANTINE.name).to_pylist(), key=lambda r: r["item"]
            )
    return found


def rejection_counts(store: ArtifactStore, result: Mapping[str, Any]) -> dict[str, int]:
    """Objects dropped before triangulation, by reason (rovervision.match.REASONS)."""
    counts: dict[str, int] = {}
    for row in rows(store, result, "match_rejections", ["reason", "objects"]):
        counts[row["reason"]] = counts.get(row["reason"], 0) + row["objects"]
    return dict(sorted(counts.items()))
