"""The training-set stage and flow: a synthetic drop to labelled keypoints, split by scene."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import enhance, ingest, training_set
from rovervision.training_set import EDGE_JUMP


@pytest.fixture(scope="module")
def drop(synth_drop):
    return synth_drop(SynthOptions(sites=1, frames=3, seed=8))


def test_stage_labels_every_pair_once_with_its_truth(drop, tmp_path):
    store = open_store(str(tmp_path / "store"))
    pairs = ingest.stage.execute(ingest.IngestConfig(), {"drop": str(drop)}, store).outputs["pairs"]
    enhanced = enhance.stage.execute(enhance.EnhanceConfig(), {"pairs": pairs}, store).outputs[
        "enhanced"
    ]
    conf = training_set.TrainingSetConfig()

    def label(truth):
        inputs = {"pairs": pairs, "enhanced": enhanced, "truth": truth}
        return training_set.stage.execute(conf, inputs, store)

    result = label(str(drop / "truth"))
    ref = result.outputs["training_set"]
    assert result.counts == {"keypoints": ref.rows, "pairs_labelled": 3} and not result.reused
    rows = store.read_table(ref).to_pylist()
    assert len({r["pair_id"] for r in rows}) == 3
    for pair_id in {r["pair_id"] for r in rows}:
        assert len({r["split"] for r in rows if r["pair_id"] == pair_id}) == 1
    cahv = np.array([[r["x_m"], r["y_m"], r["z_m"]] for r in rows])
    true = np.array(
        [
            [r["truth_x_m"] or np.nan, r["truth_y_m"] or np.nan, r["truth_z_m"] or np.nan]
            for r in rows
        ]
    )
    ranges = np.array([r["range_m"] for r in rows])
    jump = np.array([r["truth_jump_m"] if r["truth_jump_m"] is not None else np.nan for r in rows])
    smooth = jump < EDGE_JUMP * ranges
    error = np.linalg.norm(cahv - true, axis=1)[smooth] / ranges[smooth]
    assert np.median(error) < 0.01
    again = label(str(drop / "truth"))
    assert again.outputs["training_set"] == ref and again.reused  # nothing recomputed
    assert again.counts["pairs_labelled"] == 0
    without = label(None)  # other labels, so another set: no truth
    assert without.counts["pairs_labelled"] == 3
    without = without.outputs["training_set"]
    assert without.key != ref.key
    assert all(r["truth_x_m"] is None for r in store.read_table(without).to_pylist())
    with pytest.raises(FileNotFoundError, match="options.json"):
        label(str(tmp_path))


@pytest.mark.slow
def test_flow_and_cli(prefect_server, drop, tmp_path):
    result = CliRunner().invoke(
        app,
        [
            "build-training-set",
            "--drop",
            str(drop),
            "--store",
            str(tmp_path / "store"),
            "--truth",
            str(drop / "truth"),
        ],
        terminal_width=120,
    )
    assert result.exit_code == 0, result.output
    assert "keypoints" in result.output
    store = open_store(str(tmp_path / "store"))
    (manifest,) = store.catalog("training_set").to_pylist()
    ref = store.ref("training_set", manifest["key"])
    assert isinstance(ref, ArtifactRef) and ref.rows > 100
