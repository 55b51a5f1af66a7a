"""The artifact store: atomic Parquet files under one root, and the committed artifacts in it.

A store is a pyarrow filesystem and a root path inside it (a local folder, or
``bucket/prefix`` on S3). Every file is written whole or not at all: locally to a
hidden temporary sibling, flushed to disk, then renamed over the target; on S3 in one
upload, which becomes visible only when complete. An artifact is visible only once its
manifest exists, and readers read only the files that manifest lists, so a crashed or
concurrent writer can leave unlisted files behind but never a half-read artifact
(`storage.gc` sweeps those up).

Reading a committed artifact without this module: its data files keep their partition
columns, so read them with hive discovery off (it would turn the columns into
dictionaries in pyarrow and re-type them from folder names in DuckDB), and read the files
its manifest lists (paths relative to the store root), not a ``data/**`` glob, which also
finds files of writers that never committed. From the store root, in DuckDB::

    SET VARIABLE files = (SELECT list(f.path) FROM (SELECT unnest(files) AS f
                          FROM 'artifacts/<stage>/<key>/_manifest.parquet'));
    SELECT * FROM read_parquet(getvariable('files'), hive_partitioning = false);
    SELECT stage, key, created FROM 'artifacts/*/*/_manifest.parquet';  -- the catalog

and in pyarrow ``pyarrow.dataset.dataset(paths, format="parquet")`` or, for a folder,
``pq.read_table(folder, partitioning=None)``.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import pyarrow as pa
import pyarrow.fs as pafs

from roverpipeline.schemas import MANIFEST, ArtifactRef, FileEntry, Manifest, SchemaSpec, get_spec
from roverpipeline.schemas.spec import SchemaVersionError
from roverpipeline.storage import layout
from roverpipeline.storage.claims import Claim
from roverpipeline.storage.errors import ArtifactNotFoundError, IntegrityError
from roverpipeline.storage.parquet_io import decode, encode
from roverpipeline.storage.writer import ArtifactWriter
from rovervision import __version__

_T = TypeVar("_T")
_R = TypeVar("_R")


def _parallel(function: Callable[[_T], _R], items: Sequence[_T]) -> list[_R]:
    """Map over items on threads: reads are I/O-bound, and on S3 latency-bound."""
    if len(items) <= 1:
        return [function(item) for item in items]
    with ThreadPoolExecutor(max_workers=min(16, len(items))) as pool:
        return list(pool.map(function, items))


def _fsync(path: str) -> None:
    """Flush a local file's (or folder's) data to disk; pyarrow's streams do not."""
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _naming(err: OSError, where: str) -> OSError:
    """`err` as one line that names `where`, of the same type and errno."""
    if err.errno is None:
        return type(err)(f"{where}: {err}")
    return OSError(err.errno, f"{where}: {os.strerror(err.errno)}")


def _concat(tables: list[pa.Table], spec: SchemaSpec, columns: Sequence[str] | None) -> pa.Table:
    if tables:
        return pa.concat_tables(tables)
    empty = spec.stamped_schema.empty_table()
    return empty.select(list(columns)) if columns is not None else empty


class ArtifactStore:
    """Atomic Parquet files under `root` of `filesystem`, and the artifacts committed there."""

    def __init__(self, filesystem: pafs.FileSystem, root: str, uri: str | None = None) -> None:
        self.filesystem = filesystem
        self.root = root.rstrip("/")
        self.uri = uri or self.root
        self._local = isinstance(filesystem, pafs.LocalFileSystem)

    def __repr__(self) -> str:
        return f"ArtifactStore({self.uri!r})"

    # Files: the primitives every part of the store (and quarantine, registry) builds on.

    def describe(self, path: str) -> str:
        """The full location of a store-relative path, for messages."""
        return f"{self.uri}/{path}"

    def _full(self, path: str) -> str:
        return f"{self.root}/{path}"

    def file_exists(self, path: str) -> bool:
        """Whether a file is at the store-relative `path`."""
        return self.filesystem.get_file_info(self._full(path)).type == pafs.FileType.File

    def list_files(self, folder: str) -> list[str]:
        """Store-relative paths of the Parquet files under `folder`, sorted.

        Names starting with ``.`` or ``_`` (temporary files, manifests) are left out, as
        pyarrow datasets do.
        """
        selector = pafs.FileSelector(self._full(folder), recursive=True, allow_not_found=True)
        prefix = f"{self.root}/"
        return sorted(
            info.path[len(prefix) :]
            for info in self.filesystem.get_file_info(selector)
            if info.type == pafs.FileType.File
            and info.base_name.endswith(".parquet")
            and not info.base_name.startswith((".", "_"))
        )

    def _put_bytes(self, path: str, data: bytes) -> None:
        """Write `data` at `path` whole; a failure names the file (its errno kept, which
        tells a retry from a disk that is full or read-only)."""
        try:
            if self._local:
                self._put_local(self._full(path), data)
            else:
                with self.filesystem.open_output_stream(self._full(path)) as out:
                    out.write(data)
        except OSError as err:
            raise _naming(err, self.describe(path)) from err

    def _put_local(self, full: str, data: bytes) -> None:
        parent, name = full.rsplit("/", 1)
        self.filesystem.create_dir(parent, recursive=True)
        temporary = f"{parent}/{layout.temporary_name(name)}"
        try:
            with self.filesystem.open_output_stream(temporary) as out:
                out.write(data)
            _fsync(temporary)
            self.filesystem.move(temporary, full)
        except BaseException:
            if self.filesystem.get_file_info(temporary).type != pafs.FileType.NotFound:
                self.filesystem.delete_file(temporary)
            raise
        if os.name == "posix":  # the rename itself survives a power cut only once synced
            _fsync(parent)

    @staticmethod
    def _checked_path(path: str) -> str:
        """`path` if every segment of it is a plain name; no empty, hidden or `..` segment,
        so a caller's path can neither leave the store nor pass for a temporary file."""
        if not isinstance(path, str) or not path:
            raise ValueError(f"store path {path!r} must be a non-empty relative path")
        for segment in path.split("/"):
            layout.check_segment(segment, f"store path {path!r}: segment")
        return path

    def put_bytes(self, path: str, data: bytes) -> None:
        """Write `data` whole at the store-relative `path`, replacing any file there.

        For files that are not Parquet tables, such as run reports: written as every store
        file is (a temporary sibling renamed locally, one upload on S3), so a reader sees
        the old file or the new one, never part of one.
        """
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise TypeError(f"data for {self.describe(path)} must be bytes, got {type(data)}")
        self._put_bytes(self._checked_path(path), bytes(data))

    def put_bytes_if_changed(self, path: str, data: bytes) -> bool:
        """`put_bytes` unless the file at `path` holds these bytes already; whether it wrote
        (a re-run that finds its files written writes nothing)."""
        if self.file_exists(path) and self.read_bytes(path) == data:
            return False
        self.put_bytes(path, data)
        return True

    def read_bytes(self, path: str) -> bytes:
        """The bytes of the file at the store-relative `path`; FileNotFoundError names it."""
        full = self._full(self._checked_path(path))
        try:
            with self.filesystem.open_input_stream(full) as stream:
                return stream.readall()
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.describe(path)}: no such file") from None
        except OSError as err:
            raise _naming(err, self.describe(path)) from err

    def missing_files(self, paths: Iterable[str]) -> list[str]:
        """Those of the store-relative `paths` that are not in the store, sorted; one listing
        per artifact's data folder, not a request per file."""
        folders: dict[str, set[str]] = {}
        for path in paths:
            data = layout.is_data_file(path)  # artifacts/<stage>/<key>/data/...
            folder = "/".join(path.split("/")[:4]) if data else path.rsplit("/", 1)[0]
            folders.setdefault(folder, set()).add(path)

        def missing(folder: str) -> set[str]:
            selector = pafs.FileSelector(self._full(folder), recursive=True, allow_not_found=True)
            there = {
                info.path[len(self.root) + 1 :] for info in self.filesystem.get_file_info(selector)
            }
            return folders[folder] - there

        return sorted(set().union(*_parallel(missing, list(folders))))

    def claim(self, folder: str) -> Claim:
        """A claim on the store-relative `folder` for a writer to take (storage.claims)."""
        return Claim(self, folder)

    def put_file(self, path: str, table: pa.Table, spec: SchemaSpec) -> FileEntry:
        """Write `table` as `spec` at `path`, atomically, replacing any file there."""
        encoded = encode(table, spec)
        self._put_bytes(path, encoded.data)
        return FileEntry(path, encoded.rows, len(encoded.data), encoded.sha256)

    def put_content_addressed(self, folder: str, table: pa.Table, spec: SchemaSpec) -> FileEntry:
        """Write `table` under `folder`, named by its content, so that equal writes coincide."""
        encoded = encode(table, spec)
        path = f"{folder}/{layout.content_name(encoded.sha256)}"
        self._put_bytes(path, encoded.data)
        return FileEntry(path, encoded.rows, len(encoded.data), encoded.sha256)

    def read_file(
        self,
        path: str,
        expected: str | None = None,
        columns: Sequence[str] | None = None,
        sha256: str | None = None,
    ) -> pa.Table:
        """Read the Parquet file at `path`, refusing a schema stamp this code cannot read.

        `expected` is the schema name the caller needs; with `sha256` the whole file is
        read and checked first, otherwise only the requested columns are fetched.
        """
        full, name = self._full(path), self.describe(path)
        try:
            if sha256 is None:
                with self.filesystem.open_input_file(full) as source:
                    return decode(source, name, expected, columns)
            with self.filesystem.open_input_stream(full) as stream:
                data = stream.readall()
        except FileNotFoundError:
            raise FileNotFoundError(f"{name}: no such file") from None
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise IntegrityError(f"{name}: sha256 is {actual}, its manifest says {sha256}")
        return decode(pa.BufferReader(data), name, expected, columns)

    # Artifacts: committed by their manifest, addressed by (stage, key).

    @staticmethod
    def _address(stage_or_ref: str | ArtifactRef, key: str | None) -> tuple[str, str]:
        if isinstance(stage_or_ref, ArtifactRef):
            if key is not None:
                raise TypeError("give an ArtifactRef or a stage and a key, not both")
            return stage_or_ref.stage, stage_or_ref.key
        if key is None:
            raise TypeError("a stage needs a key")
        return stage_or_ref, key

    def exists(self, stage_or_ref: str | ArtifactRef, key: str | None = None) -> bool:
        """Whether the artifact is committed (its manifest is there)."""
        return self.file_exists(layout.manifest_path(*self._address(stage_or_ref, key)))

    def manifest(self, stage_or_ref: str | ArtifactRef, key: str | None = None) -> Manifest:
        """The committed artifact's manifest; ArtifactNotFoundError if it is not committed."""
        stage, key = self._address(stage_or_ref, key)
        path = layout.manifest_path(stage, key)
        try:
            table = self.read_file(path, MANIFEST.name)
        except FileNotFoundError:
            raise ArtifactNotFoundError(
                f"no committed artifact {stage}/{key} in {self.uri} (no {self.describe(path)})"
            ) from None
        manifest = Manifest.from_table(table, self.describe(path))
        if (manifest.stage, manifest.key) != (stage, key):
            raise IntegrityError(
                f"{self.describe(path)}: manifest is for "
                f"{manifest.stage}/{manifest.key}, not {stage}/{key}"
            )
        return manifest

    def ref(self, stage: str, key: str) -> ArtifactRef:
        """The reference to a committed artifact, for a task that finds its output done."""
        return self.manifest(stage, key).ref()

    def _file_reader(
        self, ref: ArtifactRef, columns: Sequence[str] | None, verify: bool
    ) -> tuple[Manifest, SchemaSpec, Callable[[FileEntry], pa.Table]]:
        """The manifest of `ref`, its spec, and a checked reader of one of its files."""
        manifest = self.manifest(ref)
        source = self.describe(layout.manifest_path(ref.stage, ref.key))
        spec = get_spec(manifest.schema_name)
        if manifest.schema_version not in spec.readable_versions():
            raise SchemaVersionError(
                f"{source}: schema {spec.name!r} is version {manifest.schema_version} in the "
                f"manifest, this code reads version {spec.version}"
            )

        def read(entry: FileEntry) -> pa.Table:
            try:
                table = self.read_file(
                    entry.path, spec.name, columns, entry.sha256 if verify else None
                )
            except FileNotFoundError as error:
                raise IntegrityError(f"{source} lists a missing file: {error}") from None
            if table.num_rows != entry.rows:
                raise IntegrityError(
                    f"{self.describe(entry.path)}: {table.num_rows} rows, "
                    f"its manifest says {entry.rows}"
                )
            return table

        return manifest, spec, read

    def read_table(
        self, ref: ArtifactRef, columns: Sequence[str] | None = None, verify: bool = True
    ) -> pa.Table:
        """All rows of a committed artifact, from the files its manifest lists.

        Each file's schema stamp and row count are checked, and with `verify` (the
        default) its sha256 too, which costs reading every file whole.
        """
        manifest, spec, read = self._file_reader(ref, columns, verify)
        return _concat(_parallel(read, manifest.files), spec, columns)

    def iter_tables(
        self, ref: ArtifactRef, columns: Sequence[str] | None = None, verify: bool = True
    ) -> Iterator[pa.Table]:
        """The artifact's rows file by file (as written, one chunk each), checked like
        read_table, so a stage over image bytes holds one chunk in memory, not the drop."""
        manifest, _, read = self._file_reader(ref, columns, verify)
        for entry in manifest.files:
            yield read(entry)

    def catalog(self, stage: str | None = None) -> pa.Table:
        """One row per committed artifact (its manifest), sorted by stage and key."""
        manifests = _parallel(
            lambda address: self.manifest(*address).to_table(), self.committed(stage)
        )
        return _concat(manifests, MANIFEST, None)

    def committed(self, stage: str | None = None) -> list[tuple[str, str]]:
        """(stage, key) of every committed artifact (its manifest is there), sorted, without
        reading a manifest: what a check of the store goes through even if one does not read."""
        if stage is None:
            stages = self._children(layout.ARTIFACTS)
        else:
            stages = [layout.check_segment(stage, "stage")]
        keys = [
            (name, key) for name in stages for key in self._children(f"{layout.ARTIFACTS}/{name}")
        ]
        infos = self.filesystem.get_file_info(
            [self._full(layout.manifest_path(name, key)) for name, key in keys]
        )
        return [address for address, info in zip(keys, infos) if info.type == pafs.FileType.File]

    def _children(self, folder: str) -> list[str]:
        selector = pafs.FileSelector(self._full(folder), allow_not_found=True)
        return sorted(
            info.base_name
            for info in self.filesystem.get_file_info(selector)
            if info.type == pafs.FileType.Directory
        )

    def writer(
        self,
        stage: str,
        spec: SchemaSpec,
        *,
        stage_version: int,
        params: Mapping[str, Any],
        inputs: Iterable[str | ArtifactRef] = (),
        partition_by: Sequence[str] = (),
        code_version: str = __version__,
    ) -> ArtifactWriter:
        """A writer for the artifact `stage` makes from `params` and `inputs`.

        The key is computed here from exactly what the manifest records, so the two can
        never disagree; `writer.committed` tells a task the work is already done.
        """
        return ArtifactWriter(
            self,
            stage,
            spec,
            stage_version=stage_version,
            params=params,
            inputs=inputs,
            partition_by=partition_by,
            code_version=code_version,
        )
