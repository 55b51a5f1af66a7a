"""The nightly run's report: outcomes and quarantine, the contact sheet of pairs with their
boxes and distances, the objects table, the rejections, and the distances against the truth
where a synthetic drop's truth folder is given."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from roverpipeline.reports import html, sections
from roverpipeline.reports.publish import report_path, save_report
from roverpipeline.reports.run_artifacts import artifact_refs
from roverpipeline.storage import ArtifactStore, open_store

FLOW = "nightly"


def nightly_page(
    store: ArtifactStore,
    result: Mapping[str, Any],
    *,
    drop: str,
    truth: str | None = None,
    store_uri: str | None = None,
) -> str:
    """The report of a nightly flow's `result` (the dict the flow returns) as one HTML page;
    a run whose drop paired nothing new (no stage after ingest ran) shows its outcomes only."""
    parts = [sections.outcomes(store, result), sections.quarantine(store, result)]
    if "objects" in artifact_refs(result):
        parts += [
            sections.contact_sheet(store, result),
            sections.objects_table(store, result),
            sections.rejections(store, result),
        ]
        if truth is not None:
            parts.append(sections.distances(store, result, truth))
    intro = sections.intro(store_uri or store.uri, drop)
    return html.page("Nightly run report", intro, parts)


def write_nightly_report(
    store_uri: str, result: dict, *, drop: str, truth: str | None = None
) -> str:
    """Write the report of a nightly run into its store, at reports/nightly/<key>.html;
    returns where it is (a file path for a local store, an s3:// URI otherwise)."""
    store = open_store(store_uri)
    page = nightly_page(store, result, drop=drop, truth=truth, store_uri=store_uri)
    return save_report(store, report_path(FLOW, result), page)
