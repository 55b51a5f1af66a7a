"""The weekly retraining flow under a real Prefect server: a drop's training set rebuilt,
a network trained on it and registered, promoted once, and a second run promoting nothing."""

from __future__ import annotations

import pytest

from storage import ModelRegistry, open_store
from synth.generate import SynthOptions, generate

pytest.importorskip("torch", reason="training needs the [train] extra")
pytest.importorskip("onnx")


@pytest.mark.slow
def test_retrain_builds_trains_and_promotes_once(tmp_path, monkeypatch):
    from prefect.testing.utilities import prefect_test_harness

    from flows.retrain import retrain_distances

    generate(tmp_path / "drop", SynthOptions(sites=3, frames=4, seed=57, size=(256, 256)))
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    run = {
        "drop": str(tmp_path / "drop"),
        "store": str(tmp_path / "store"),
        "out": str(tmp_path / "networks"),
        "variants": ("physics",),
    }
    with prefect_test_harness(server_startup_timeout=90):
        first = retrain_distances(**run)
        second = retrain_distances(**run)
    built = first["training_set"]
    assert set(built["splits"]) == {"train", "val", "test"}
    assert second["training_set"]["training_set"] == built["training_set"]  # found, not rebuilt
    trained = first["trained"]["physics"]
    assert trained["promoted"] and not second["trained"]["physics"]["promoted"]
    rig_id = open_store(run["store"]).read_table(
        open_store(run["store"]).ref("pairs", built["pairs"]["key"]), columns=["rig_id"]
    )["rig_id"][0].as_py()
    current = ModelRegistry(open_store(run["store"])).current(rig_id, "distance-physics")
    assert current["sha256"] == trained["sha256"]
    assert (tmp_path / "networks" / "distance-physics.md").is_file()
