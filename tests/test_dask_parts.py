"""The per-pair stages run in parts on a real Dask cluster (prefect-dask's DaskTaskRunner on a
LocalCluster of two worker processes) make the artifacts a run in one piece makes: the same
keys and the same rows; and each run finds the other's work done."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from roverpipeline.flows.cluster import check_dask_address
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions

PER_PAIR = ("enhanced", "detections", "matches", "match_rejections", "objects")
SORT_BY = ("pair_id", "side", "detection", "object", "keypoint")


@pytest.fixture(scope="module")
def drop(synth_drop) -> Path:
    return synth_drop(SynthOptions(sites=1, frames=5, seed=31, size=(256, 256)))


@pytest.fixture(scope="module")
def parted_run(prefect_api, drop, tmp_path_factory) -> tuple[Path, dict]:
    """A run in parts of 2 on the cluster (about 20 s here), made once: each test works on a
    copy of its store."""
    from roverpipeline.flows.nightly import nightly

    store = tmp_path_factory.mktemp("parted") / "store"
    with prefect_api.active():
        result = nightly(drop=str(drop), store=str(store), dask="local:2", part_pairs=2)
    return store, result


def _copy(parted_run: tuple[Path, dict], tmp_path: Path) -> tuple[Path, dict]:
    """The shared run's store copied into the test's folder, and the run's result."""
    store, result = parted_run
    shutil.copytree(store, tmp_path / "store")
    return tmp_path / "store", result


def _rows(store, ref: dict) -> list[dict]:
    table = open_store(str(store)).read_table(ArtifactRef.from_dict(ref)).to_pylist()
    columns = [c for c in SORT_BY if table and c in table[0]]
    return sorted(table, key=lambda row: tuple(str(row[c]) for c in columns))


@pytest.mark.slow
@pytest.mark.long
def test_parts_on_a_dask_cluster_make_the_artifacts_of_one_run(
    prefect_server, drop, parted_run, tmp_path
):
    from roverpipeline.flows.nightly import nightly

    whole = nightly(drop=str(drop), store=str(tmp_path / "whole"))
    parted_store, parted = _copy(parted_run, tmp_path)
    assert parted["counts"] == whole["counts"] and parted["counts"]["pairs"] == 5
    assert whole["counts"]["objects"] > 0
    for name in PER_PAIR:
        assert parted[name]["key"] == whole[name]["key"], name
        assert parted[name]["stage"] == whole[name]["stage"], name
        assert _rows(parted_store, parted[name]) == _rows(tmp_path / "whole", whole[name])
    store = open_store(str(parted_store))
    assert len(store.catalog("pairs.part")) == 3  # 5 pairs in parts of 2
    assert len(store.catalog("enhance")) == 1  # the stage's catalog holds the whole only
    # each finds the other's work: a run in one piece on the parted store writes nothing
    again = nightly(drop=str(drop), store=str(parted_store))
    assert again["reused"] and again["objects"] == parted["objects"]


@pytest.mark.slow
@pytest.mark.long
def test_parts_done_before_a_crash_are_found(prefect_server, drop, parted_run, tmp_path):
    """A run whose parts were committed but never joined (it died) joins them; none is
    computed again, and the joined artifacts are those of a run in one piece."""
    from roverpipeline.flows.nightly import nightly
    from roverpipeline.flows.parts import stages_in_parts

    path, first = _copy(parted_run, tmp_path)
    store_uri = str(path)
    store = open_store(store_uri)
    for stage in ("enhance", "detect", "match", "match_rejections", "triangulate"):
        for row in store.catalog(stage).to_pylist():  # undo the joins: the parts stay
            (path / "artifacts" / stage / row["key"] / "_manifest.parquet").unlink()
    assert len(store.catalog("enhance")) == 0 and len(store.catalog("enhance.part")) == 3
    parts_before = {row["key"]: row["created"] for row in store.catalog().to_pylist()}
    again = nightly(drop=str(drop), store=store_uri, dask="local:2", part_pairs=2)
    assert again["objects"] == first["objects"] and again["counts"] == first["counts"]
    assert again["reused"] is False  # the joins were written again
    for row in store.catalog().to_pylist():
        if row["stage"].endswith(".part"):
            assert parts_before[row["key"]] == row["created"]  # no part recomputed
    assert stages_in_parts.name == "stages-in-parts"


def _die_after_enhance(store: Path) -> None:
    """The store as a run leaves it that died once enhance was committed: no artifact of a
    later stage, whole or part."""
    for stage in ("detect", "match", "match_rejections", "triangulate"):
        for folder in (stage, f"{stage}.part"):
            shutil.rmtree(store / "artifacts" / folder, ignore_errors=True)


def _assert_same_artifacts(store: Path, result: dict, parted_run: tuple[Path, dict]) -> None:
    """The artifacts of `result` are those of the clean run in parts: same keys, same rows."""
    clean_store, clean = parted_run
    assert result["counts"] == clean["counts"]
    for name in PER_PAIR:
        assert result[name]["key"] == clean[name]["key"], name
        assert _rows(store, result[name]) == _rows(clean_store, clean[name]), name


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.parametrize("dask", ["local:2", None], ids=["in-parts", "in-one-piece"])
def test_a_run_in_parts_that_died_after_enhance_resumes(
    prefect_server, drop, parted_run, tmp_path, dask
):
    """Issue 37: enhance found whole handed the parts of detect no `enhanced` (KeyError). Its
    parts are found done and handed on; a resumed run in one piece takes the joined whole."""
    from roverpipeline.flows.nightly import nightly

    path, _ = _copy(parted_run, tmp_path)
    _die_after_enhance(path)
    parts_before = {
        row["key"]: row["created"] for row in open_store(str(path)).catalog().to_pylist()
    }
    again = nightly(drop=str(drop), store=str(path), dask=dask, part_pairs=2)
    _assert_same_artifacts(path, again, parted_run)
    assert again["reused"] is False
    for row in open_store(str(path)).catalog("enhance.part").to_pylist():
        assert parts_before[row["key"]] == row["created"]  # no part of enhance recomputed


@pytest.mark.slow
@pytest.mark.long
def test_a_run_in_one_piece_that_died_after_enhance_resumes_in_parts(
    prefect_server, drop, parted_run, tmp_path
):
    """A whole enhance that no run in parts made: its parts are made for detect's parts, and
    the whole stays as it was."""
    from roverpipeline.flows.nightly import nightly
    from roverpipeline.tasks import enhance, ingest

    store_uri = str(tmp_path / "store")
    store = open_store(store_uri)
    pairs = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs["pairs"]
    enhanced = enhance.stage.execute(enhance.EnhanceConfig(), {"pairs": pairs}, store).outputs[
        "enhanced"
    ]
    again = nightly(drop=str(drop), store=store_uri, dask="local:2", part_pairs=2)
    _assert_same_artifacts(tmp_path / "store", again, parted_run)
    assert (
        store.manifest(enhanced).created
        == store.manifest(ArtifactRef.from_dict(again["enhanced"])).created
    )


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
