"""The nightly and reconstruct flows end to end on S3 (moto's server): the drop, the store and
the site files' `out` on s3:// prefixes give the artifacts a local run gives: the same keys
(but the exports', whose key names `out`), the same manifests and tables (the locations in
them aside) and the same exported files, byte for byte.

A drop's key is its listing's digest (names, sizes and modification times), so the local
copy is given the times S3 gave the uploaded objects: the two are then one drop read twice.

(tests/test_ingest.py reads a drop on S3 with the ingest stage alone; tests/test_export.py
exports a local store's site to an s3:// prefix. Here the drop, the store and `out` of both
flows are on S3; only the synthetic truth, for the truth poses, is read from a folder.)
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import pytest

from roverpipeline.storage import ArtifactStore, open_store
from roverpipeline.storage.drops import open_drop
from roverpipeline.synth.generate import SynthOptions

# tests/test_export.py's site (1 site, 2 pairs): rendered once a session for both
SITE = SynthOptions(sites=1, frames=2, seed=9, size=(256, 256))
NAMES_OUT = {"exports"}  # the stages whose key names where they write (`out`)


def _files(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` by its path there."""
    return {
        p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()
    }


def _objects(s3, uri: str) -> dict[str, bytes]:
    """Every object under the s3:// prefix `uri` by its path there."""
    client, prefix = s3.client(), uri.removeprefix(f"s3://{s3.bucket}/") + "/"
    found = {}
    for page in client.get_paginator("list_objects_v2").paginate(Bucket=s3.bucket, Prefix=prefix):
        for item in page.get("Contents", []):
            body = client.get_object(Bucket=s3.bucket, Key=item["Key"])["Body"].read()
            found[item["Key"].removeprefix(prefix)] = body
    return found


def _run(drop: str, store: str, out: str, truth: str) -> tuple[dict, dict]:
    """The nightly flow on `drop` into `store`, then the reconstruction of its site (truth
    poses) writing the site's files under `out`."""
    from roverpipeline.flows.nightly import nightly
    from roverpipeline.flows.reconstruct import reconstruct

    night = nightly(drop=drop, store=store)
    sites = reconstruct(drop=drop, store=store, out=out, poses="truth", truth=truth)
    return night, sites


def _comparable(value: Any, places: dict[str, str]) -> Any:
    """`value` with each local location in a string written as its S3 one, and NaN as a
    string, so that rows compare with ==."""
    if isinstance(value, str):
        for local, remote in places.items():
            value = value.replace(local, remote)
        return value
    if isinstance(value, float) and math.isnan(value):
        return "NaN"
    if isinstance(value, dict):
        return {k: _comparable(v, places) for k, v in value.items()}
    if isinstance(value, list):
        return [_comparable(v, places) for v in value]
    return value


def _manifests(store: ArtifactStore) -> dict[tuple[str, str], dict]:
    """Each committed artifact's manifest row, by (stage, key)."""
    return {(row["stage"], row["key"]): row for row in store.catalog().to_pylist()}


def _by_location(manifests: dict[tuple[str, str], dict]) -> set[tuple[str, str]]:
    """The (stage, key) of each artifact whose key names no location outside the store."""
    return {address for address in manifests if address[0] not in NAMES_OUT}


def _made_of(row: dict) -> dict:
    """What a manifest says an artifact is made of and how: all but its key, its files
    (their digests cover the locations some tables hold) and when it was made."""
    return {k: v for k, v in row.items() if k not in ("key", "files", "created")}


def _same_run(result: dict, places: dict[str, str]) -> dict:
    """A flow's result as both runs give it alike: without where its report went and the
    exports' key."""
    kept = {k: v for k, v in result.items() if k != "report"}
    if "exports" in kept:
        kept["exports"] = {k: v for k, v in kept["exports"].items() if k != "key"}
    return _comparable(kept, places)


@pytest.mark.slow
@pytest.mark.long
def test_the_flows_on_s3_make_what_they_make_locally(
    prefect_server, synth_drop, s3_server, tmp_path, monkeypatch
):
    # the drop and store are reached as the AWS CLI reaches them: by the usual variables
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.url)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", s3_server.credentials["access_key"])
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", s3_server.credentials["secret_key"])
    monkeypatch.setenv("AWS_DEFAULT_REGION", s3_server.credentials["region"])
    root = synth_drop(SITE)
    truth = str(root / "truth")  # read from a folder on either side
    local = {"drop": root, "store": tmp_path / "store", "out": tmp_path / "sites"}
    remote = {name: s3_server.uri() for name in local}
    client = s3_server.client()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        key = f"{remote['drop'].removeprefix(f's3://{s3_server.bucket}/')}/{path.relative_to(root)}"
        client.put_object(Bucket=s3_server.bucket, Key=key, Body=path.read_bytes())
    listed = open_drop(remote["drop"])
    for path, mtime_ns in listed.modified.items():
        os.utime(root / path, ns=(mtime_ns, mtime_ns))
    assert open_drop(str(root)).digest == listed.digest

    here = _run(*(str(local[name]) for name in ("drop", "store", "out")), truth)
    there = _run(remote["drop"], remote["store"], remote["out"], truth)

    places = {str(local[name]): remote[name] for name in local}
    for ran_here, ran_there in zip(here, there, strict=True):
        assert ran_there["report"].startswith(f"{remote['store']}/reports/"), ran_there
        assert "report" in ran_here, ran_here
        assert _same_run(ran_here, places) == _same_run(ran_there, {})
    night, sites = here
    assert night["counts"]["pairs"] == 2 and night["counts"]["products_new"] == 4
    assert sites["counts"]["files_written"] > 0

    store_here, store_there = open_store(str(local["store"])), open_store(remote["store"])
    manifests, manifests_there = _manifests(store_here), _manifests(store_there)
    assert {"products", "pairs", "objects", "poses", "site_models", "exports"} <= {
        row["schema_name"] for row in manifests.values()
    }
    # the same artifacts under the same keys, but the exports' (its key names `out`)
    assert _by_location(manifests) == _by_location(manifests_there)
    (exported,), (exported_there,) = (
        [address for address in found if address[0] in NAMES_OUT]
        for found in (manifests, manifests_there)
    )
    addresses = [(a, a) for a in manifests if a != exported] + [(exported, exported_there)]
    for address, address_there in addresses:
        row, row_there = manifests[address], manifests_there[address_there]
        assert _comparable(_made_of(row), places) == _made_of(row_there), address
        rows = store_here.read_table(store_here.ref(*address)).to_pylist()
        rows_there = store_there.read_table(store_there.ref(*address_there)).to_pylist()
        assert _comparable(rows, places) == _comparable(rows_there, {}), address

    files = _files(local["out"])
    [site] = {path.split("/")[0] for path in files}
    assert {f"{site}/cloud.ply", f"{site}/mesh.ply", f"{site}/checks.json"} <= files.keys()
    assert f"{site}/{site}-terrain.tif" in files
    assert _objects(s3_server, remote["out"]) == files  # byte for byte
