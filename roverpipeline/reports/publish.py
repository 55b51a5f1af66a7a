"""Where a run's report goes: into the store beside the artifacts, named by the run's artifact
keys, and linked from a Prefect markdown artifact.

The name is a hash of the artifact keys the run made or found, so the same run (the same
drop into the same store, the same code) always names the same report, and a re-run that
finds everything done finds its report already written and writes nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from roverpipeline.reports.run_artifacts import artifact_refs
from roverpipeline.schemas import canonical_json
from roverpipeline.storage import ArtifactStore
from roverpipeline.storage.layout import check_segment

REPORTS = "reports"  # the store's folder of run reports
_ARTIFACT_NAME = re.compile(r"[a-z0-9]+(-[a-z0-9]+)*")  # what Prefect takes as an artifact key


def report_key(result: Mapping[str, Any]) -> str:
    """32 hex digits of the sha256 of the run's artifact keys, by artifact name."""
    keys = {name: r.key for name, r in artifact_refs(result).items()}
    if not keys:
        raise ValueError("the run's result names no artifact; there is nothing to report")
    return hashlib.sha256(canonical_json(keys, "artifact keys").encode("ascii")).hexdigest()[:32]


def report_path(flow: str, result: Mapping[str, Any]) -> str:
    """The store-relative path of a `flow` run's report: reports/<flow>/<key>.html."""
    return f"{REPORTS}/{check_segment(flow, 'flow name')}/{report_key(result)}.html"


def save_report(store: ArtifactStore, path: str, page: str) -> str:
    """Write `page` at `path` in `store` unless the same bytes are there already; returns
    where it is (a file path for a local store, the s3:// URI otherwise)."""
    store.put_bytes_if_changed(path, page.encode("utf-8"))
    return store.describe(path)


def _link(where: str) -> str:
    """A URL for `where`: a file: URI for a local path, the URI itself otherwise."""
    if "://" in where:
        return where
    return Path(where).absolute().as_uri()


def publish_report(name: str, where: str) -> None:
    """A Prefect markdown artifact `<name>-report` (e.g. nightly-report) linking to the
    report at `where`, so the run's page in the Prefect UI leads to it."""
    if not _ARTIFACT_NAME.fullmatch(name):
        raise ValueError(f"report name {name!r} must be lowercase letters, digits and dashes")
    from prefect.artifacts import create_markdown_artifact

    shown = where.replace("`", "%60")
    markdown = (
        f"## {name} run report\n\n"
        f"[open the report]({_link(where).replace(')', '%29').replace(' ', '%20')})\n\n"
        f"`{shown}`\n"
    )
    create_markdown_artifact(
        key=f"{name}-report", markdown=markdown, description=f"the {name} run's HTML report"
    )


def report_after_run(name: str, write: Callable[[], str]) -> dict[str, str]:
    """The run's report written and published, as {"report": where}; or, where writing it
    fails, {"report_error": why} and a warning in the run's log. The report comes after the
    stages have committed, so a problem in it never fails the run."""
    try:
        where = write()
        publish_report(name, where)
    except Exception as err:  # noqa: BLE001 - any failure of the report is the report's alone
        why = f"{type(err).__name__}: {err}"
        from prefect.exceptions import MissingContextError
        from prefect.logging import get_run_logger

        with contextlib.suppress(MissingContextError):  # outside a flow run: no run logger
            get_run_logger().warning("the %s report was not written: %s", name, why)
        return {"report_error": why}
    return {"report": where}
