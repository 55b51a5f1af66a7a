"""Checking a store's committed artifacts against their manifests, and repairing what fails.

A manifest lists each data file of its artifact with its sha256. `find_problems` reads every
listed file whole and hashes it (a file listed by several artifacts once), and names each
file that is missing or whose bytes are not those recorded, and each manifest that does not
read. `repair` removes the manifest of each broken artifact, checked again just before: a
stage skips its work only when the manifest is there, so the next run makes the artifact
again, under the same key (made of the stage, its version, parameters and input keys, never
of bytes), its content-named files written over the broken ones. The files the removed
manifest listed are then listed by none, and `store gc` sweeps those no run writes again.

Artifacts built on a broken one are kept unless their own files are broken too: they were
made while their input was whole (reading it checked each file's sha256), and the input made
again has the key they name, so they stay what a run makes of it. One that lists a broken
file of another (a stage joined from its parts, a training set) lists the same bytes, and is
found broken itself. A manifest written by code that reads its schema differently (a newer
release) is reported, never removed: this code cannot tell what it lists.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.parquet as pq

from roverpipeline.schemas import MANIFEST, Manifest
from roverpipeline.schemas.spec import NAME_KEY, VERSION_KEY, SchemaError, SchemaVersionError
from roverpipeline.storage import layout
from roverpipeline.storage.errors import ArtifactNotFoundError, IntegrityError
from roverpipeline.storage.store import ArtifactStore

MISSING = "missing"
_CHUNK = 1 << 20


@dataclass(frozen=True)
class Problem:
    """A broken artifact's file (store-relative; its manifest's, if that does not read) and
    what is wrong with it; `repairable` unless it is a manifest this code cannot read."""

    stage: str
    key: str
    path: str
    problem: str
    repairable: bool = True


def _sha256(store: ArtifactStore, path: str) -> str | None:
    """The sha256 of the file at `path`, read in chunks; None if it is not there."""
    digest = hashlib.sha256()
    try:
        with store.filesystem.open_input_stream(f"{store.root}/{path}") as stream:
            while chunk := stream.read(_CHUNK):
                digest.update(chunk)
    except FileNotFoundError:
        return None
    return digest.hexdigest()


def _newer(store: ArtifactStore, path: str) -> bool:
    """Whether the file at `path` is a manifest of a version after the one this code reads."""
    with store.filesystem.open_input_file(f"{store.root}/{path}") as source:
        metadata = pq.read_schema(source).metadata or {}
    version = metadata.get(VERSION_KEY, b"").decode()
    named = metadata.get(NAME_KEY) == MANIFEST.name.encode()
    return named and version.isdigit() and int(version) > MANIFEST.version


def _manifest(store: ArtifactStore, stage: str, key: str) -> Manifest | Problem | None:
    """The committed manifest of stage/key, the problem reading it, or None if it is gone."""
    path = layout.manifest_path(stage, key)
    try:
        return store.manifest(stage, key)
    except ArtifactNotFoundError:
        return None
    except (SchemaError, IntegrityError, pa.ArrowException) as error:
        if isinstance(error, SchemaVersionError) and _newer(store, path):
            return Problem(stage, key, path, f"written by newer code: {error}", False)
        return Problem(stage, key, path, f"manifest does not read: {error}")


def _check(store: ArtifactStore, addresses: Sequence[tuple[str, str]]) -> list[Problem]:
    """The problems of the artifacts at `addresses`, each file read once however many list
    it."""
    problems: list[Problem] = []
    manifests: list[Manifest] = []
    with ThreadPoolExecutor(max_workers=16) as pool:  # reads are I/O-bound, on S3 latency-bound
        for found in pool.map(lambda address: _manifest(store, *address), addresses):
            if isinstance(found, Problem):
                problems.append(found)
            elif found is not None:
                manifests.append(found)
        paths = sorted({entry.path for manifest in manifests for entry in manifest.files})
        digests = dict(zip(paths, pool.map(lambda path: _sha256(store, path), paths)))
    for manifest in manifests:
        for entry in manifest.files:
            actual = digests[entry.path]
            if actual is None:
                problems.append(Problem(manifest.stage, manifest.key, entry.path, MISSING))
            elif actual != entry.sha256:
                problem = f"sha256 is {actual}, its manifest says {entry.sha256}"
                problems.append(Problem(manifest.stage, manifest.key, entry.path, problem))
    return sorted(problems, key=lambda p: (p.stage, p.key, p.path))


def find_problems(store: ArtifactStore) -> tuple[int, list[Problem]]:
    """How many artifacts `store` has committed, and the problems of each broken one, sorted
    by stage, key and file."""
    addresses = store.committed()
    return len(addresses), _check(store, addresses)


def repair(store: ArtifactStore, problems: Sequence[Problem]) -> list[tuple[str, str]]:
    """Remove the manifest of each artifact `problems` names as repairable if it is broken
    still when checked again (a run may have written its files anew since); returns the
    (stage, key) of those removed."""
    removed = []
    for stage, key in dict.fromkeys((p.stage, p.key) for p in problems if p.repairable):
        if not any(problem.repairable for problem in _check(store, [(stage, key)])):
            continue
        try:
            store.filesystem.delete_file(f"{store.root}/{layout.manifest_path(stage, key)}")
        except FileNotFoundError:
            continue
        removed.append((stage, key))
    return removed
