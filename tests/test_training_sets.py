"""The store-wide training sets: every pair of the store labelled once and kept, one set per
rig assembled from the stored labels, splits that follow the scene, filters, and the CLI."""

from __future__ import annotations

import json
import shutil

import cv2
import pytest
from test_ingest import declare_file, left_labels
from typer.testing import CliRunner

import roverpipeline.tasks.training_set as training_sets
from roverpipeline.cli.main import app
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import enhance, ingest
from roverpipeline.tasks.readers import LABELS
from roverpipeline.tasks.training_set import Filters, NoPairs, build_sets, sets_by_rig
from rovervision.training_set import LabelConfig, split_of

LABEL = LabelConfig()


@pytest.fixture(scope="module")
def drops(synth_drop):
    """Three drops of one rig (acquired on three days) and one of another rig."""
    return {
        name: synth_drop(SynthOptions(sites=1, frames=2, seed=seed, size=(256, 256), rig=rig))
        for name, seed, rig in (("a", 21, "isro"), ("b", 22, "isro"), ("c", 23, "isro"))
        + (("other", 24, "cahvor"),)
    }


def nightly_ingest(store, drop):
    """What the nightly flow leaves of a drop that labelling reads: its pairs and images."""
    pairs = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs["pairs"]
    enhance.stage.execute(enhance.EnhanceConfig(), {"pairs": pairs}, store)
    return pairs


def pair_ids(store, pairs) -> set[str]:
    return set(store.read_table(pairs, columns=["pair_id"]).column("pair_id").to_pylist())


def count_calls(monkeypatch, name: str) -> list:
    """Record each call of tasks.training_set's `name` (and still make it)."""
    calls = []
    real = getattr(training_sets, name)

    def counted(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(training_sets, name, counted)
    return calls


def invoke(*args: str):
    return CliRunner().invoke(app, ["build-training-set", *args], terminal_width=200)


@pytest.mark.slow
def test_cli_builds_from_the_whole_store_and_labels_only_new_pairs(
    prefect_server, drops, tmp_path, monkeypatch
):
    store_uri = str(tmp_path / "store")
    store = open_store(store_uri)
    held = pair_ids(store, nightly_ingest(store, drops["a"])) | pair_ids(
        store, nightly_ingest(store, drops["b"])
    )
    truths = [arg for name in ("a", "b", "c") for arg in ("--truth", str(drops[name] / "truth"))]
    labelled = count_calls(monkeypatch, "label_pair")
    decoded = count_calls(monkeypatch, "decode_image")
    first = invoke("--store", store_uri, *truths, "--json", str(tmp_path / "1.json"))
    assert first.exit_code == 0, first.output
    after_two = len(labelled)
    third = invoke(
        "--drop",
        str(drops["c"]),
        "--store",
        store_uri,
        *truths,
        "--json",
        str(tmp_path / "2.json"),
    )
    assert third.exit_code == 0, third.output
    again = invoke("--store", store_uri, *truths, "--json", str(tmp_path / "3.json"))
    assert again.exit_code == 0, again.output
    # a rig the store lacks, told by the flow after the drop is ingested
    lacking = invoke("--drop", str(drops["c"]), "--store", store_uri, "--rig", "0" * 64)
    assert lacking.exit_code == 2 and "no pair of rig" in lacking.output, lacking.output
    one, two, three = (json.loads((tmp_path / f"{k}.json").read_text()) for k in (1, 2, 3))

    assert len(held) == 4 and after_two == 4 and "keypoints" in first.output
    assert (one["pairs"], one["new_pairs"], one["labelled"]) == (4, 4, 4)
    (rig,) = one["rigs"]
    built = one["rigs"][rig]
    ref = store.ref("training_set", built["training_set"]["key"])
    rows = store.read_table(ref).to_pylist()
    assert {r["pair_id"] for r in rows} == held  # the pairs of both drops
    assert one["keypoints"] == built["keypoints"] == ref.rows == len(rows)
    for name in ("train", "val", "test"):
        split_rows = [r for r in rows if r["split"] == name]
        assert one["splits"][name]["keypoints"] == len(split_rows)
        assert one["splits"][name]["pairs"] == len({r["pair_id"] for r in split_rows})
    assert sum(s["pairs"] for s in one["splits"].values()) == 4
    for pair_id in held:  # each pair took the truth folder holding its frames
        assert any(r["truth_x_m"] is not None for r in rows if r["pair_id"] == pair_id)

    # the third drop: only its two pairs are labelled, and only their images decoded
    assert len(labelled) == after_two + 2 and len(decoded) == 2 * len(labelled)
    assert (two["pairs"], two["new_pairs"], two["labelled"]) == (6, 2, 2)
    assert two["rigs"][rig]["previous"] == built["training_set"]["key"]
    assert len(store.catalog(LABELS)) == 6
    # nothing new: the same set, nothing labelled, no image read
    assert (three["pairs"], three["new_pairs"], three["labelled"]) == (6, 0, 0)
    assert three["rigs"][rig]["training_set"] == two["rigs"][rig]["training_set"]
    assert len(labelled) == after_two + 2 and len(decoded) == 2 * len(labelled)


def test_a_redelivered_product_stays_in_its_split(drops, tmp_path):
    store = open_store(str(tmp_path / "store"))
    nightly_ingest(store, drops["a"])
    before = build_sets(store, LABEL)
    (rig,) = before["rigs"]
    old_ref = store.ref("training_set", before["rigs"][rig]["training_set"]["key"])
    old = {r["pair_id"]: r["split"] for r in store.read_table(old_ref).to_pylist()}

    again = tmp_path / "redelivered"
    shutil.copytree(drops["a"], again)
    label = left_labels(again)[0]
    image = cv2.imread(str(label.with_suffix(".png")), cv2.IMREAD_UNCHANGED)
    image[10:20, 10:20] = 255 - image[10:20, 10:20]
    data = cv2.imencode(".png", image)[1].tobytes()
    label.with_suffix(".png").write_bytes(data)
    declare_file(label, data)
    (new_pair,) = pair_ids(store, nightly_ingest(store, again))
    assert f"{label.stem}.v2+" in new_pair

    after = build_sets(store, LABEL)
    assert (after["labelled"], after["pairs"], after["new_pairs"]) == (1, 2, 1)
    assert after["skipped"] == {"superseded": 1}
    ref = store.ref("training_set", after["rigs"][rig]["training_set"]["key"])
    now = {r["pair_id"]: r["split"] for r in store.read_table(ref).to_pylist()}
    (old_pair,) = set(old) - set(now)  # version 1 gave way to version 2
    assert old_pair.startswith(f"{label.stem}.v1+") and new_pair in now
    assert now[new_pair] == old[old_pair] == split_of(label.stem)


def test_two_rigs_give_two_sets_and_filters_choose_pairs(drops, tmp_path, monkeypatch):
    from roverpipeline.flows.train_ann import train_networks
    from roverpipeline.training.ann_data import load_training_data

    store = open_store(str(tmp_path / "store"))
    isro = store.read_table(nightly_ingest(store, drops["a"])).to_pylist()
    other = store.read_table(nightly_ingest(store, drops["other"])).to_pylist()
    isro_rig, other_rig = isro[0]["rig_id"], other[0]["rig_id"]
    assert isro_rig != other_rig

    both = build_sets(store, LABEL)
    assert set(both["rigs"]) == {isro_rig, other_rig} and both["pairs"] == 4
    for rig, built in both["rigs"].items():
        ref = store.ref("training_set", built["training_set"]["key"])
        assert {r["rig_id"] for r in store.read_table(ref).to_pylist()} == {rig}  # never mixed
        data = load_training_data(store, ref, rig)
        assert data.rig_id == rig and data.rig.rig_id == rig
        assert sum(len(s.xyz) for s in data.splits.values()) == built["keypoints"]
    assert {rig: m.key for rig, m in sets_by_rig(store).items()} == {
        rig: built["training_set"]["key"] for rig, built in both["rigs"].items()
    }

    def rigs_of(**filters) -> set[str]:
        built = build_sets(store, LABEL, filters=Filters(**filters))
        assert built["labelled"] == 0  # the labels are found, whatever the filter
        return set(built["rigs"])

    isro_day, other_day = isro[0]["acquisition_date"], other[0]["acquisition_date"]
    assert other_day < isro_day
    assert rigs_of(rig_id=other_rig) == {other_rig}
    assert rigs_of(since=isro_day) == {isro_rig}
    assert rigs_of(until=other_day) == {other_rig}
    assert rigs_of(mission=isro[0]["mission"], since=other_day, until=isro_day) == {
        isro_rig,
        other_rig,
    }
    with pytest.raises(NoPairs, match="none matches the filters"):
        build_sets(store, LABEL, filters=Filters(mission="no-such-mission"))
    with pytest.raises(NoPairs, match=f"no pair of rig {'0' * 64}"):
        build_sets(store, LABEL, filters=Filters(rig_id="0" * 64))

    # the training flow trains each rig on its newest set, into a folder of its own
    trained = []

    def train(store_uri, key, variant, out, rig_id):
        trained.append((key, variant, out, rig_id))
        return {"rig_id": rig_id}

    monkeypatch.setattr("roverpipeline.flows.train_ann.train_ann_variant", train)
    newest = {rig: m.key for rig, m in sets_by_rig(store).items()}
    every = train_networks.fn(store.uri, str(tmp_path / "nets"), variants=("physics",))
    assert set(every) == {f"physics@{rig[:12]}" for rig in newest}
    assert sorted(trained) == sorted(
        (key, "physics", str(tmp_path / "nets" / rig[:12]), rig) for rig, key in newest.items()
    )
    one = train_networks.fn(store.uri, str(tmp_path / "one"), variants=("paper",), rig_id=isro_rig)
    assert one == {"paper": {"rig_id": isro_rig}}
    assert trained[-1] == (newest[isro_rig], "paper", str(tmp_path / "one"), isro_rig)
    with pytest.raises(LookupError, match="no training set of rig"):
        train_networks.fn(store.uri, str(tmp_path / "x"), rig_id="0" * 64)


def test_bad_input_is_one_line_and_exit_status_2(drops, tmp_path):
    def refused(*args: str) -> str:
        result = invoke(*args)
        assert result.exit_code == 2, result.output
        assert result.output.strip().count("\n") == 0, result.output
        return result.output

    assert "no store there" in refused("--store", str(tmp_path / "nowhere"))
    (tmp_path / "empty").mkdir()
    assert "holds no pairs" in refused("--store", str(tmp_path / "empty"))
    store = open_store(str(tmp_path / "store"))
    nightly_ingest(store, drops["a"])
    assert f"no pair of rig {'0' * 64}" in refused("--store", store.uri, "--rig", "0" * 64)
    assert "not a date" in refused("--store", store.uri, "--since", "last week")
    assert "is after" in refused(
        "--store", store.uri, "--since", "2024-01-02", "--until", "2024-01-01"
    )
    assert "options.json" in refused("--store", store.uri, "--truth", str(tmp_path / "empty"))
