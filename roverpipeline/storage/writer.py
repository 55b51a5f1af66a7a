"""Writing one artifact: data files chunk by chunk, then the manifest that commits them.

Typical task body::

    with store.writer("detect", DETECTIONS, stage_version=1, params=conf,
                      inputs=[pairs_ref], partition_by=layout.IMAGE_PARTITIONS) as out:
        if not out.committed:            # a re-run finds the work done and skips it
            for chunk in chunks:
                out.write(detect(chunk))
    return out.ref

Leaving the block cleanly commits; an exception commits nothing. Committing an artifact
that is already committed leaves it as it is.

Before its first file, a writer claims its artifact's folder (storage.claims), so that a
sweep of the store (storage.gc) beside it keeps what it writes, and it lets go once it has
committed or failed. At its commit it renews the claim, naming the files it adopted, and
checks that every file it lists is there: one that is not (removed by hand, or by a sweep
while the writer was stopped past its claim's life) ends the commit with an IntegrityError,
nothing committed, rather than a manifest listing a missing file.

Two writers racing on one key both write complete, content-named files; each checks for a
manifest just before writing its own, and if both pass that check the later manifest
replaces the earlier one whole, so readers always see one complete artifact. A file both
wrote is claimed by both, so a sweep keeps it while either is at work.
"""

from __future__ import annotations

import contextlib
import weakref
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime, timezone
from types import TracebackType
from typing import Any, Protocol, final

import pyarrow as pa

from roverpipeline.schemas import (
    MANIFEST,
    ArtifactRef,
    FileEntry,
    Manifest,
    SchemaSpec,
    artifact_key,
)
from roverpipeline.schemas.keys import canonical_json
from roverpipeline.schemas.spec import SchemaVersionError
from roverpipeline.storage import layout
from roverpipeline.storage.claims import Claim
from roverpipeline.storage.errors import IntegrityError


class FileTarget(Protocol):
    """What a writer needs of the store it writes into (storage.store.ArtifactStore)."""

    def exists(self, stage: str, key: str) -> bool: ...

    def manifest(self, stage: str, key: str) -> Manifest: ...

    def describe(self, path: str) -> str: ...

    def claim(self, folder: str) -> Claim: ...

    def missing_files(self, paths: Iterable[str]) -> list[str]: ...

    def put_file(self, path: str, table: pa.Table, spec: SchemaSpec) -> FileEntry: ...

    def put_content_addressed(
        self, folder: str, table: pa.Table, spec: SchemaSpec
    ) -> FileEntry: ...


def _split(table: pa.Table, columns: Sequence[str]) -> list[tuple[str, pa.Table]]:
    """The rows of `table` grouped by the values of `columns`, each with its hive folder."""
    if not columns:
        return [("", table)]
    groups: dict[tuple[Any, ...], list[int]] = {}
    for index, values in enumerate(zip(*(table.column(c).to_pylist() for c in columns))):
        groups.setdefault(values, []).append(index)
    parts = [
        (layout.partition_dir(columns, values), table.take(rows)) for values, rows in groups.items()
    ]
    return sorted(parts, key=lambda part: part[0])


@final
class ArtifactWriter:
    """Writes one artifact of `spec` and commits it on a clean exit; see the module doc."""

    def __init__(
        self,
        store: FileTarget,
        stage: str,
        spec: SchemaSpec,
        *,
        stage_version: int,
        params: Mapping[str, Any],
        inputs: Iterable[str | ArtifactRef],
        partition_by: Sequence[str],
        code_version: str,
        keyed_as: str | None = None,
    ) -> None:
        layout.check_segment(stage, "stage")
        if isinstance(inputs, str):
            raise TypeError(f"inputs must be a sequence of keys or refs, got the str {inputs!r}")
        for column in partition_by:
            if column not in spec.schema.names:
                raise ValueError(f"partition column {column!r} is not in schema {spec.name!r}")
            layout.check_segment(column, "partition column")
        self.stage = stage
        self.spec = spec
        self.input_keys = tuple(
            item.key if isinstance(item, ArtifactRef) else item for item in inputs
        )
        # a part of a stage's artifact is stored under a stage of its own but keyed as the
        # stage keys its output, so the stage finds its part done by the key it computes
        self.key = artifact_key(keyed_as or stage, stage_version, params, self.input_keys)
        self._store = store
        self._stage_version = stage_version
        self._params = canonical_json(dict(params), "params")
        self._partition_by = tuple(partition_by)
        self._code_version = code_version
        self._files: list[FileEntry] = []
        self._closed = False
        self._claim: Claim | None = None
        self._let_go: weakref.finalize | None = None
        self._manifest = self._committed_manifest()

    def _committed_manifest(self) -> Manifest | None:
        if not self._store.exists(self.stage, self.key):
            return None
        manifest = self._store.manifest(self.stage, self.key)
        if (manifest.schema_name, manifest.schema_version) != (self.spec.name, self.spec.version):
            raise SchemaVersionError(
                f"{self._store.describe(layout.manifest_path(self.stage, self.key))}: committed "
                f"with schema {manifest.schema_name!r} v{manifest.schema_version}, this writer "
                f"writes {self.spec.name!r} v{self.spec.version}; bump the stage version"
            )
        return manifest

    @property
    def committed(self) -> bool:
        """Whether the artifact is committed: already at the start, or by this writer."""
        return self._manifest is not None

    @property
    def ref(self) -> ArtifactRef:
        """The committed artifact; only once `committed`."""
        if self._manifest is None:
            raise RuntimeError(f"artifact {self.stage}/{self.key} is not committed yet")
        return self._manifest.ref()

    def adopt(self, files: Iterable[FileEntry]) -> None:
        """Make data files already in the store (the parts' files of an artifact made in
        parts) files of this artifact too. Ignored if it was already committed."""
        if self._closed:
            raise RuntimeError(f"writer for {self.stage}/{self.key} is closed")
        if self._manifest is None:
            self._files.extend(files)

    def write(self, table: pa.Table) -> None:
        """Add a chunk of rows. Ignored if the artifact was already committed at the start."""
        if self._closed:
            raise RuntimeError(f"writer for {self.stage}/{self.key} is closed")
        if self._manifest is not None:
            return
        if self._claim is None:
            # a store that takes no claim takes no data file either, whose error names the
            # file; and a claim lost here is taken again, and the files checked, at the commit
            with contextlib.suppress(OSError):
                self._take_claim()
        folder = layout.data_dir(self.stage, self.key)
        for partition, part in _split(self.spec.conform(table), self._partition_by):
            if part.num_rows:
                where = f"{folder}/{partition}" if partition else folder
                self._files.append(self._store.put_content_addressed(where, part, self.spec))

    def _take_claim(self, adopted: Iterable[str] = ()) -> None:
        """Claim the artifact's folder and the `adopted` files (see the module doc); a writer
        dropped unclosed lets go when it is collected, rather than keep its folder from every
        sweep while the process lives."""
        if self._claim is None:
            self._claim = self._store.claim(layout.artifact_dir(self.stage, self.key))
            self._let_go = weakref.finalize(self, self._claim.release)
        self._claim.take(adopted)

    def _commit(self) -> None:
        if self._manifest is None:
            self._manifest = self._committed_manifest()  # a racing writer may have won
        if self._manifest is not None:
            return
        folder = layout.artifact_dir(self.stage, self.key)
        self._take_claim(e.path for e in self._files if not e.path.startswith(f"{folder}/"))
        missing = self._store.missing_files(entry.path for entry in self._files)
        if missing:
            raise IntegrityError(
                f"{self.stage}/{self.key} is not committed: {len(missing)} of its files are "
                f"gone from the store, {self._store.describe(missing[0])} first; run it again"
            )
        manifest = Manifest(
            stage=self.stage,
            key=self.key,
            schema_name=self.spec.name,
            schema_version=self.spec.version,
            stage_version=self._stage_version,
            code_version=self._code_version,
            params=self._params,
            inputs=self.input_keys,
            partition_by=self._partition_by,
            created=datetime.now(timezone.utc),
            files=tuple(self._files),
        )
        self._store.put_file(
            layout.manifest_path(self.stage, self.key), manifest.to_table(), MANIFEST
        )
        self._manifest = manifest

    def __enter__(self) -> ArtifactWriter:
        if self._closed:
            raise RuntimeError(f"writer for {self.stage}/{self.key} is closed")
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self._closed = True
        try:
            if exc_type is None:
                self._commit()
        finally:
            if self._let_go is not None:
                self._let_go()
