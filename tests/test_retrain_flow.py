"""The weekly retraining flow under a real Prefect server: the store's training set rebuilt
with a drop, a network trained on it and registered, promoted once, and a second run from
the store alone labelling and promoting nothing."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.storage import ModelRegistry, open_store
from roverpipeline.synth.generate import SynthOptions, generate

pytest.importorskip("torch", reason="training needs the [train] extra")
pytest.importorskip("onnx")


@pytest.mark.slow
@pytest.mark.long
def test_retrain_builds_trains_and_promotes_once(prefect_server, tmp_path):
    from roverpipeline.flows.retrain import retrain_distances

    generate(tmp_path / "drop", SynthOptions(sites=3, frames=4, seed=57, size=(256, 256)))
    run = {
        "drop": str(tmp_path / "drop"),
        "store": str(tmp_path / "store"),
        "out": str(tmp_path / "networks"),
        "variants": ("physics",),
    }
    first = retrain_distances(**run)
    second = retrain_distances(**{**run, "drop": None})  # from the store alone
    other = "0" * 64
    refused = CliRunner().invoke(
        app,
        ["train-ann", "--store", run["store"], "--out", str(tmp_path / "o"), "--rig", other],
    )
    built = first["training_set"]
    (rig_id,) = built["rigs"]
    assert built["pairs"] == built["new_pairs"] == built["labelled"] == 12
    assert all(built["splits"][name]["pairs"] for name in ("train", "val", "test"))
    rebuilt = second["training_set"]
    assert rebuilt["labelled"] == rebuilt["new_pairs"] == 0  # found, not rebuilt
    assert rebuilt["rigs"][rig_id]["training_set"] == built["rigs"][rig_id]["training_set"]
    trained = first["trained"][rig_id]["physics"]
    assert trained["rig_id"] == rig_id
    assert trained["training_set"] == built["rigs"][rig_id]["training_set"]["key"]
    assert trained["promoted"] and not second["trained"][rig_id]["physics"]["promoted"]
    current = ModelRegistry(open_store(run["store"])).current(rig_id, "distance-physics")
    assert current["sha256"] == trained["sha256"]
    assert (tmp_path / "networks" / "distance-physics.md").is_file()
    assert refused.exit_code == 2
    assert f"no training set of rig {other}; sets exist for {rig_id}" in refused.output
