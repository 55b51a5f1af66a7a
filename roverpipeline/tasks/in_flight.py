"""Which pair a stage is working on, kept on local disk while native code (OpenCV,
onnxruntime, Open3D) runs on it, so that a run killed by a crash there is known the next time
by the pair it died on.

A segmentation fault or an abort in a native library ends the process: no Python handler
runs and nothing is committed. The stage names the pair in a small file before each pair and
clears it after; the next run of the same stage and key finds the name left behind, counts
that pair as crashed, and leaves it out with a quarantine row, so one bad pair costs one run
instead of every run of the drop. The file lives beside the user's caches (not in the store:
an S3 write per pair would cost more than the work), and goes once the stage commits.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from roverpipeline.schemas import QUARANTINE, QuarantineEntry, entries_to_table
from roverpipeline.storage import ArtifactStore

CRASH_CODE = "native_crash"  # the quarantine code of a pair a stage's process died on


def journal_root() -> Path:
    """Where the in-flight files go: the user's cache folder."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "rover-vision" / "in-flight"


class InFlight:
    """The in-flight record of one stage run (its stage, output key and store), and the
    quarantine rows of the items (pairs, sites) earlier runs died on."""

    def __init__(self, stage: str, output_key: str, store: ArtifactStore, libraries: str):
        digest = hashlib.sha256(store.uri.encode()).hexdigest()[:16]
        self.path = journal_root() / f"{stage}-{output_key}-{digest}.json"
        self.stage, self.output_key, self.store = stage, output_key, store
        self.libraries = libraries  # named in the quarantine rows
        self._crashed = self._read()
        self.skipped: list[QuarantineEntry] = []

    def _read(self) -> list[str]:
        """The pairs earlier runs died on: those they had recorded as crashed, and the one in
        flight when the last of them ended."""
        try:
            state = json.loads(self.path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return []
        crashed = list(state.get("crashed", []))
        if state.get("current") and state["current"] not in crashed:
            crashed.append(state["current"])
        return crashed

    def crashed(self, item: str) -> bool:
        """Whether an earlier run died on `item`; if so it is counted as skipped here."""
        if item not in self._crashed:
            return False
        self.skipped.append(
            QuarantineEntry(
                item,
                self.stage,
                CRASH_CODE,
                f"an earlier run of the {self.stage} stage died in native code ({self.libraries})"
                " on this item; it is left out so the rest of the run gets its results",
            )
        )
        return True

    def _write(self, current: str | None) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        temporary = self.path.with_suffix(".tmp")
        temporary.write_text(json.dumps({"crashed": self._crashed, "current": current}))
        os.replace(temporary, self.path)  # a crash mid-write leaves the old record whole

    @contextmanager
    def on(self, pair_id: str) -> Iterator[None]:
        """Record `pair_id` as in flight for the duration (a Python exception clears it: only
        a death of the process leaves it behind)."""
        self._write(pair_id)
        try:
            yield
        finally:
            self._write(None)

    def write_skipped(self) -> None:
        """The skipped items' quarantine rows, into the store beside the stage's artifact (to
        be called before its commit)."""
        if self.skipped:
            path = f"quarantine/{self.stage}/{self.output_key}.parquet"
            self.store.put_file(path, entries_to_table(self.skipped), QUARANTINE)

    def clear(self) -> None:
        """The stage committed: nothing of this run is in flight or owed."""
        self.path.unlink(missing_ok=True)
