"""`eval-distances` where there is nothing to score: a drop whose only pair is in the training
split, plots of no finite distance, and figures with NaN, which strict JSON cannot hold."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from prefect.testing.utilities import prefect_test_harness
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.flows.stages import OBJECTS, shared_stages
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks import training_set
from roverpipeline.training.distance_plots import plot_error_by_distance, plot_true_vs_predicted
from roverpipeline.training.eval_detector import json_safe
from roverpipeline.training.eval_distances import NoHeldOutPairs, evaluate
from rovervision.shipped import shipped_model
from rovervision.training_set import split_of

SEED_OF_A_TRAINING_PAIR = 3  # its one pair falls in the train split


@pytest.fixture(scope="module")
def drop(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval-faults") / "drop"
    generate(root, SynthOptions(sites=1, frames=1, seed=SEED_OF_A_TRAINING_PAIR))
    return root


@pytest.fixture(scope="module")
def staged(drop, tmp_path_factory):
    """The nightly and training-set stages on `drop`, run without Prefect."""
    store = open_store(str(tmp_path_factory.mktemp("eval-faults-store")))
    made = {"drop": str(drop), "truth": str(drop / "truth")}
    for stage, conf in [
        *shared_stages(OBJECTS),
        (training_set.stage, training_set.TrainingSetConfig()),
    ]:
        made.update(stage.execute(conf, made, store).outputs)
    return store, made


def _evaluate(staged, drop, splits):
    store, made = staged
    networks = {
        "paper": shipped_model("distance-paper.onnx"),
        "physics": shipped_model("distance-physics.onnx"),
    }
    refs = (made[name] for name in ("training_set", "objects", "matches"))
    return evaluate(store, *refs, drop / "truth", networks, splits)


def _strict(text: str) -> dict:
    assert "NaN" not in text and "Infinity" not in text
    return json.loads(text)


def test_the_drop_has_one_pair_in_the_train_split(staged):
    store, made = staged
    (pair_id,) = {r["pair_id"] for r in store.read_table(made["pairs"]).to_pylist()}
    assert split_of(pair_id) == "train"


def test_no_held_out_pair_is_refused_before_scoring(staged, drop):
    with pytest.raises(NoHeldOutPairs, match="none of its 1 pair.* in the test split"):
        _evaluate(staged, drop, ("test",))


def test_every_pair_of_a_drop_is_scored_into_strict_json(staged, drop):
    summary, _ = _evaluate(staged, drop, ("train", "val", "test"))
    figures = _strict(json.dumps(json_safe(summary), allow_nan=False))
    assert figures["held_out_pairs"] == 1 and figures["n_points"] > 0
    assert len(figures["bands"]) == 4 and figures["bands"][0]["n_points"] > 0


def test_nan_becomes_null_in_lists_and_dicts_alike():
    scores = {"median_cm": math.nan, "iqr_cm": [math.nan, 2.0], "bands": [{"n": (math.nan,)}]}
    figures = _strict(json.dumps(json_safe(scores), allow_nan=False))
    assert figures == {"median_cm": None, "iqr_cm": [None, 2.0], "bands": [{"n": [None]}]}


def _arrays(n: int, fill: float) -> dict:
    points = np.full((n, 3), fill)
    return {
        "cahv": points,
        "truth": points,
        "origin": np.zeros(3),
        "paper": points,
        "physics": points,
    }


@pytest.mark.parametrize("arrays", [_arrays(0, 1.0), _arrays(40, math.nan)], ids=["empty", "nan"])
def test_plots_of_no_finite_distance_are_skipped(arrays, tmp_path):
    assert plot_true_vs_predicted(arrays, tmp_path) is None
    assert plot_error_by_distance(arrays, tmp_path) is None
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
@pytest.mark.long
def test_the_command_says_no_pair_is_held_out_and_suggests_all(drop, tmp_path, monkeypatch):
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    out = tmp_path / "eval" / "distances.json"
    args = ["eval-distances", "--drop", str(drop), "--truth", str(drop / "truth")]
    args += ["--store", str(tmp_path / "store"), "--json", str(out)]
    with prefect_test_harness(server_startup_timeout=90):
        refused = CliRunner().invoke(app, args, terminal_width=400)
        assert refused.exit_code == 2, refused.output
        (line,) = [x for x in refused.output.splitlines() if x.startswith("error:")]
        assert "no held-out pair" in line and "--pairs all" in line
        assert not out.exists()
        scored = CliRunner().invoke(app, [*args, "--pairs", "all"], terminal_width=400)
    assert scored.exit_code == 0, scored.output
    assert _strict(out.read_text())["held_out_pairs"] == 1
