"""The reference to a committed artifact that tasks pass to each other instead of arrays.

A ref is small and JSON-serialisable, so Prefect can hash it, persist it and ship it to
another process; the store turns it back into tables.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, get_type_hints


@dataclass(frozen=True)
class ArtifactRef:
    """A committed artifact: where it is (stage, key) and what its files hold."""

    stage: str
    key: str
    schema_name: str
    schema_version: int
    rows: int

    def __post_init__(self) -> None:
        for name, wanted in get_type_hints(type(self)).items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, wanted):
                raise TypeError(f"ArtifactRef.{name} must be {wanted.__name__}, got {value!r}")

    def to_dict(self) -> dict[str, Any]:
        """A plain dict of JSON values."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ArtifactRef:
        """The ref `to_dict` gave; unknown or missing fields are an error, not a guess."""
        names = {field.name for field in fields(cls)}
        if set(data) != names:
            raise ValueError(f"ArtifactRef fields are {sorted(names)}, got {sorted(data)}")
        return cls(**data)
