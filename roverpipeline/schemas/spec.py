"""Named, versioned Arrow schemas, and the check every reader runs before trusting a file.

Each Parquet artifact type is a `SchemaSpec`: a name, an integer version and an Arrow
schema. Writers stamp the name and version into the file's key-value metadata; readers
look the name up in this registry and refuse a file whose version is not the one this
code reads, so a schema change can never be read silently with the wrong meaning.

Adding an artifact type is one call, in the module that owns its records::

    DETECTIONS = register(SchemaSpec("detections", 1, pa.schema([...])))

Changing the columns of a registered type means bumping its version. A version that only
adds nullable columns says so in `added` (version -> the columns it added); files of the
versions before it stay readable, the added columns read as nulls, so a store's history
(products ingested months ago) needs no rewrite.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import pyarrow as pa

NAME_KEY = b"rover_vision.schema_name"
VERSION_KEY = b"rover_vision.schema_version"


class SchemaError(ValueError):
    """A table or a file does not have the columns its schema promises."""


class SchemaVersionError(SchemaError):
    """A file's schema name is unknown here, or its version is not the one this code reads."""


@dataclass(frozen=True)
class SchemaSpec:
    """One Parquet artifact type: what its files are called in metadata and what they hold."""

    name: str
    version: int
    schema: pa.Schema
    added: tuple[tuple[int, tuple[str, ...]], ...] = ()  # (version, the nullable columns it added)

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ValueError(f"schema name {self.name!r} must be non-empty [A-Za-z0-9_]")
        if isinstance(self.version, bool) or not isinstance(self.version, int) or self.version < 1:
            raise ValueError(f"schema {self.name!r}: version must be an int >= 1")
        if self.schema.metadata:
            raise ValueError(f"schema {self.name!r}: give the bare schema, the spec adds metadata")
        for version, columns in self.added:
            if not 1 < version <= self.version:
                raise ValueError(f"schema {self.name!r}: no version {version} added columns")
            for column in columns:
                if column not in self.schema.names or not self.schema.field(column).nullable:
                    raise ValueError(
                        f"schema {self.name!r}: added column {column!r} is not a nullable column"
                    )

    def readable_versions(self) -> tuple[int, ...]:
        """The file versions this code reads: its own, and each older one that every later
        version only added columns to."""
        steps = dict(self.added)
        versions = [self.version]
        while versions[-1] in steps:
            versions.append(versions[-1] - 1)
        return tuple(versions)

    def schema_at(self, version: int) -> pa.Schema:
        """The columns a file of `version` (a readable one) holds."""
        later = {c for v, columns in self.added if v > version for c in columns}
        return pa.schema([field for field in self.schema if field.name not in later])

    def upgrade(self, table: pa.Table, version: int, columns: Sequence[str] | None) -> pa.Table:
        """`table`, read from a file of `version`, as this version's `columns` (all by
        default): the columns added since then are nulls."""
        if version == self.version:
            return table
        wanted = list(columns) if columns is not None else self.schema.names
        return pa.table(
            {
                name: table.column(name)
                if name in table.column_names
                else pa.nulls(table.num_rows, self.schema.field(name).type)
                for name in wanted
            },
            schema=pa.schema([self.schema.field(name) for name in wanted]),
        )

    @property
    def metadata(self) -> dict[bytes, bytes]:
        """The key-value metadata that marks a file as this schema at this version."""
        return {NAME_KEY: self.name.encode(), VERSION_KEY: str(self.version).encode()}

    @property
    def stamped_schema(self) -> pa.Schema:
        """The schema with its name and version attached, as written into every file."""
        return self.schema.with_metadata(self.metadata)

    def conform(self, table: pa.Table) -> pa.Table:
        """Return `table` with exactly this schema's columns, in order, types cast safely.

        Column order is free; missing or extra columns and unsafe casts are errors, so a
        stage cannot write a table that readers of this schema would misread.
        """
        expected = set(self.schema.names)
        given = set(table.column_names)
        if given != expected:
            raise SchemaError(
                f"table for schema {self.name!r} v{self.version}: "
                f"missing columns {sorted(expected - given)}, "
                f"extra columns {sorted(given - expected)}"
            )
        try:
            return table.select(self.schema.names).cast(self.stamped_schema)
        except (ValueError, TypeError, pa.ArrowNotImplementedError) as error:
            raise SchemaError(f"table for schema {self.name!r} v{self.version}: {error}") from error


_REGISTRY: dict[str, SchemaSpec] = {}


def register(spec: SchemaSpec) -> SchemaSpec:
    """Make `spec` known to readers; registering the same spec twice is harmless."""
    known = _REGISTRY.get(spec.name)
    if known is not None and known != spec:
        raise ValueError(f"schema {spec.name!r} is already registered with a different definition")
    _REGISTRY[spec.name] = spec
    return spec


def get_spec(name: str) -> SchemaSpec:
    """The spec this code reads for `name`."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise SchemaVersionError(
            f"unknown schema {name!r}; this code knows {sorted(_REGISTRY)}"
        ) from None


def check_file_schema(
    schema: pa.Schema, source: str, expected: str | None = None
) -> tuple[SchemaSpec, int]:
    """Return the spec a file's schema claims and the file's version, after checking this
    code can read it (its version, or an older one `SchemaSpec.upgrade` reads).

    `source` names the file in error messages; `expected` is the schema name the caller
    needs (a manifest says which one its data files hold).
    """
    metadata = schema.metadata or {}
    if NAME_KEY not in metadata or VERSION_KEY not in metadata:
        raise SchemaVersionError(
            f"{source}: no {NAME_KEY.decode()}/{VERSION_KEY.decode()} metadata; "
            "it was not written by the rover-vision store"
        )
    name = metadata[NAME_KEY].decode()
    version_text = metadata[VERSION_KEY].decode()
    if expected is not None and name != expected:
        raise SchemaVersionError(
            f"{source}: holds schema {name!r} v{version_text}, expected schema {expected!r}"
        )
    spec = _REGISTRY.get(name)
    if spec is None:
        raise SchemaVersionError(
            f"{source}: unknown schema {name!r} (file version {version_text}); "
            f"this code reads no version of it (known: {sorted(_REGISTRY)})"
        )
    readable = spec.readable_versions()
    if version_text not in {str(v) for v in readable}:
        raise SchemaVersionError(
            f"{source}: schema {name!r} is version {version_text} in the file, "
            f"this code reads version {_versions_text(readable)}"
        )
    version = int(version_text)
    if not schema.remove_metadata().equals(spec.schema_at(version)):
        raise SchemaError(
            f"{source}: columns do not match schema {name!r} v{version}: "
            f"file has {schema.remove_metadata()}, expected {spec.schema_at(version)}"
        )
    return spec, version


def _versions_text(versions: tuple[int, ...]) -> str:
    """'3', or '1 to 3' where older files are read too."""
    return str(versions[0]) if len(versions) == 1 else f"{versions[-1]} to {versions[0]}"
