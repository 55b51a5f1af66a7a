"""The per-pair stages run in parts on a real Dask cluster (prefect-dask's DaskTaskRunner on a
LocalCluster of two worker processes) make the artifacts a run in one piece makes: the same
keys and the same rows; and each run finds the other's work done."""

from __future__ import annotations

from pathlib import Path

import pytest

from flows.cluster import check_dask_address
from schemas import ArtifactRef
from storage import open_store
from synth.generate import SynthOptions, generate

PER_PAIR = ("enhanced", "detections", "matches", "match_rejections", "objects")
SORT_BY = ("pair_id", "side", "detection", "object", "keypoint")


@pytest.fixture(scope="module")
def drop(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("parts-drop")
    generate(root, SynthOptions(sites=1, frames=5, seed=31, size=(256, 256)))
    return root


def _rows(store, ref: dict) -> list[dict]:
    table = open_store(str(store)).read_table(ArtifactRef.from_dict(ref)).to_pylist()
    columns = [c for c in SORT_BY if table and c in table[0]]
    return sorted(table, key=lambda row: tuple(str(row[c]) for c in columns))


@pytest.mark.slow
def test_parts_on_a_dask_cluster_make_the_artifacts_of_one_run(prefect_server, drop, tmp_path):
    from flows.nightly import nightly

    whole = nightly(drop=str(drop), store=str(tmp_path / "whole"))
    parted = nightly(
        drop=str(drop), store=str(tmp_path / "parted"), dask="local:2", part_pairs=2
    )
    assert parted["counts"] == whole["counts"] and parted["counts"]["pairs"] == 5
    assert whole["counts"]["objects"] > 0
    for name in PER_PAIR:
        assert parted[name]["key"] == whole[name]["key"], name
        assert parted[name]["stage"] == whole[name]["stage"], name
        assert _rows(tmp_path / "parted", parted[name]) == _rows(tmp_path / "whole", whole[name])
    store = open_store(str(tmp_path / "parted"))
    assert len(store.catalog("pairs.part")) == 3  # 5 pairs in parts of 2
    assert len(store.catalog("enhance")) == 1  # the stage's catalog holds the whole only
    # each finds the other's work: a run in one piece on the parted store writes nothing
    again = nightly(drop=str(drop), store=str(tmp_path / "parted"))
    assert again["reused"] and again["objects"] == parted["objects"]


@pytest.mark.slow
def test_parts_done_before_a_crash_are_found(prefect_server, drop, tmp_path):
    """A run whose parts were committed but never joined (it died) joins them; none is
    computed again, and the joined artifacts are those of a run in one piece."""
    from flows.nightly import nightly
    from flows.parts import stages_in_parts

    store_uri = str(tmp_path / "store")
    first = nightly(drop=str(drop), store=store_uri, dask="local:2", part_pairs=3)
    store = open_store(store_uri)
    for stage in ("enhance", "detect", "match", "match_rejections", "triangulate"):
        for row in store.catalog(stage).to_pylist():  # undo the joins: the parts stay
            (tmp_path / "store" / "artifacts" / stage / row["key"] / "_manifest.parquet").unlink()
    assert len(store.catalog("enhance")) == 0 and len(store.catalog("enhance.part")) == 2
    parts_before = {row["key"]: row["created"] for row in store.catalog().to_pylist()}
    again = nightly(drop=str(drop), store=store_uri, dask="local:2", part_pairs=3)
    assert again["objects"] == first["objects"] and again["counts"] == first["counts"]
    assert again["reused"] is False  # the joins were written again
    for row in store.catalog().to_pylist():
        if row["stage"].endswith(".part"):
            assert parts_before[row["key"]] == row["created"]  # no part recomputed
    assert stages_in_parts.name == "stages-in-parts"


@pytest.mark.parametrize(
    "address, message",
    [("local:0", "number of workers"), ("local:x", "number of workers"), ("nohost", "scheduler")],
)
def test_a_bad_dask_address_is_refused(address, message):
    with pytest.raises(ValueError, match=message):
        check_dask_address(address)


@pytest.mark.parametrize("address", ["local:2", "tcp://10.0.0.5:8786", "scheduler:8786"])
def test_a_good_dask_address_is_taken(address):
    assert check_dask_address(address) == address
