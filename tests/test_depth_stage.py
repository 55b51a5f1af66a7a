"""The depth stage on an ingested synthetic drop: maps per frame, the key, a monocular source
aligned to the stereo and keypoint anchors, and the commands `depth` and `eval-depth`."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from roverpipeline.cli.main import app
from roverpipeline.storage import open_store
from roverpipeline.storage.quarantine import read_quarantine
from roverpipeline.synth.generate import SynthOptions
from roverpipeline.tasks import depth, detect, enhance, ingest, match
from roverpipeline.tasks.readers import read_map
from roverpipeline.training.eval_depth import truth_range
from rovervision.depth import DEPTH_ANYTHING, NONE, STEREO, RangeMap
from rovervision.depth.fuse import fuse
from rovervision.depth.metrics import depth_scores


@pytest.fixture(scope="module")
def drop(synth_drop):
    return synth_drop(SynthOptions(sites=1, frames=2, seed=23, size=(512, 512)))


@pytest.fixture(scope="module")
def staged_once(drop, tmp_path_factory):
    """The stages before depth, run once a module into a store the tests copy."""
    root = tmp_path_factory.mktemp("depth-staged") / "store"
    store = open_store(str(root))
    made = {"drop": str(drop)}
    for module, conf in (
        (ingest, ingest.IngestConfig()),
        (enhance, enhance.EnhanceConfig()),
        (detect, detect.DetectConfig()),
        (match, match.MatchStageConfig()),
    ):
        made |= module.stage.execute(conf, made, store).outputs
    return root, {name: made[name] for name in depth.INPUTS}


@pytest.fixture()
def staged(staged_once, tmp_path):
    """A copy of the staged store for the test's own depth artifacts."""
    root, inputs = staged_once
    shutil.copytree(root, tmp_path / "store")
    return open_store(str(tmp_path / "store")), inputs


def test_every_left_frame_gets_a_fused_and_a_stereo_map(drop, staged):
    store, inputs = staged
    result = depth.stage.execute(depth.DepthConfig(), inputs, store)
    ref = result.outputs["depth"]
    rows = store.read_table(ref).to_pylist()
    assert result.counts == {"depth_maps": 4} and {r["map"] for r in rows} == {"fused", "stereo"}
    for row in rows:
        ranges = read_map(row)
        assert ranges.shape == (512, 512) and row["relative"] is None
        source = read_map(row, "source")
        assert set(np.unique(source)) <= {NONE, STEREO}
        assert row["valid_share"] == pytest.approx(np.isfinite(ranges).mean())
        scores = depth_scores(ranges, truth_range(drop / "truth", row["product_id"]), (1, 10))
        assert scores["abs_rel"] < 0.015 and scores["completeness"] > 0.4
    assert depth.stage.execute(depth.DepthConfig(), inputs, store).reused  # done before
    stereo = depth.stage.execute(depth.DepthConfig(method="stereo"), inputs, store).outputs["depth"]
    assert stereo.key != ref.key  # the method is in the key


def test_a_monocular_source_is_aligned_and_keyed_by_its_bytes(staged, tmp_path):
    pytest.importorskip("transformers")
    pytest.importorskip("onnx")
    from depth_anything_models import save_tiny_model

    from roverpipeline.training.export_depth_anything import export

    store, inputs = staged
    folder = save_tiny_model(tmp_path / "da", metric=False)
    with pytest.raises(ValueError, match="roverpipeline.training.export_depth_anything"):
        depth.DepthConfig(mono="depth-anything", mono_weights=str(folder))  # convert it first
    weights = export(folder, tmp_path / "da.onnx", frame_size=(512, 512), input_size=56).out
    conf = depth.DepthConfig(mono="depth-anything", mono_weights=str(weights))
    rows = store.read_table(depth.stage.execute(conf, inputs, store).outputs["depth"]).to_pylist()
    mono = [r for r in rows if r["map"] == "depth-anything"]
    assert len(mono) == 2 and all(r["relative"] is not None for r in mono)
    for row in mono:  # random weights fit nothing: the fit is reported, flagged or not
        assert row["align_points"] > 1000 and row["align_ok"] is not None
        assert row["align_ok"] or row["align_reason"]
        assert row["model_sha256"] and len(row["model_sha256"]) == 64
    fused = [r for r in rows if r["map"] == "fused"]
    for row in fused:
        assert set(np.unique(read_map(row, "source"))) <= {NONE, STEREO, DEPTH_ANYTHING}
    key = depth.key(conf, inputs, store)
    other_folder = save_tiny_model(tmp_path / "da2", metric=False, seed=1)
    other = export(other_folder, tmp_path / "da2.onnx", frame_size=(512, 512), input_size=56).out
    assert (
        depth.key(depth.DepthConfig(mono="depth-anything", mono_weights=str(other)), inputs, store)
        != key
    )
    copy = tmp_path / "elsewhere" / "da-copy.onnx"
    copy.parent.mkdir()
    copy.write_bytes(weights.read_bytes())
    moved = depth.DepthConfig(mono="depth-anything", mono_weights=str(copy))
    assert depth.key(moved, inputs, store) == key  # the bytes, not the path


def test_our_monocular_network_fills_in_where_stereo_is_unsure(drop, staged):
    """The shipped depth-mono.onnx (no weights named): a "mono" row per frame, aligned, and
    fused maps more complete in 1-10 m than stereo alone."""
    from rovervision.depth import MONO
    from rovervision.depth.mono_net import MonoNet

    store, inputs = staged
    conf = depth.DepthConfig(mono="mono")
    rows = store.read_table(depth.stage.execute(conf, inputs, store).outputs["depth"]).to_pylist()
    assert {r["map"] for r in rows} == {"fused", "stereo", "mono"}
    sha = MonoNet().sha256
    by_map: dict[str, list] = {}
    for row in rows:
        by_map.setdefault(row["map"], []).append(row)
    assert len(by_map["mono"]) == 2
    for row in by_map["mono"]:
        assert row["relative"] is not None and read_map(row, "relative").shape == (512, 512)
        assert row["align_ok"], row["align_reason"]
        assert row["align_scale"] > 0 and row["model_sha256"] == sha
        assert set(np.unique(read_map(row, "source"))) <= {NONE, MONO}

    # the fused map takes no stereo range the stereo map lacks (its specks), but the monocular
    # map is corrected on them too: fusing the stored stereo and mono maps alone gives another
    def layers(row: dict) -> RangeMap:
        return RangeMap(*(read_map(row, layer) for layer in ("range_m", "error_m", "source")))

    stereo_maps = {r["product_id"]: layers(r) for r in by_map["stereo"]}
    mono_maps = {r["product_id"]: layers(r) for r in by_map["mono"]}
    for row in by_map["fused"]:
        fused, stereo = layers(row), stereo_maps[row["product_id"]]
        assert not (fused.source == STEREO)[~stereo.valid].any()
        alone = fuse(stereo, mono_maps[row["product_id"]], conf.fuse)
        moved = np.abs(alone.range_m - fused.range_m) > 1e-4 * fused.range_m
        assert moved.sum() > 20_000  # measured 53,680 and 34,449 of about 190,000 pixels
    completeness = {}
    for name in ("fused", "stereo"):
        pairs = [(read_map(r), truth_range(drop / "truth", r["product_id"])) for r in by_map[name]]
        predicted = np.concatenate([p.ravel() for p, _ in pairs])
        true = np.concatenate([t.ravel() for _, t in pairs])
        completeness[name] = depth_scores(predicted, true, (1, 10))["completeness"]
        if name == "fused":  # 0.049 when written: the goal for the network is 0.08
            assert depth_scores(predicted, true, (1, 10))["abs_rel"] < 0.08
    assert completeness["fused"] > completeness["stereo"]
    assert conf.key_params(sha)["mono_sha256"] == sha
    assert depth.key(conf, inputs, store) != depth.key(depth.DepthConfig(), inputs, store)
    named = depth.DepthConfig(mono="mono", mono_weights=str(MonoNet().path))
    assert depth.key(named, inputs, store) == depth.key(conf, inputs, store)  # the bytes


def test_configs_that_cannot_work_are_refused():
    with pytest.raises(ValueError, match="unknown depth method"):
        depth.DepthConfig(method="lidar")
    with pytest.raises(ValueError, match="needs a monocular source"):
        depth.DepthConfig(method="mono")
    with pytest.raises(ValueError, match="weights folder"):
        depth.DepthConfig(mono="depth-anything")


@pytest.mark.slow
def test_depth_and_eval_depth_commands(prefect_server, drop, tmp_path):
    store, out = tmp_path / "store", tmp_path / "eval"
    made = CliRunner().invoke(app, ["depth", str(drop), "--store", str(store)])
    assert made.exit_code == 0, made.output
    scored = CliRunner().invoke(
        app,
        [
            "eval-depth",
            "--drop",
            str(drop),
            "--truth",
            str(drop / "truth"),
            "--store",
            str(store),
            "--json",
            str(out / "depth.json"),
        ],
    )
    assert scored.exit_code == 0, scored.output
    previews = sorted((tmp_path / "depth-previews").glob("*.png"))
    assert len(previews) == 2
    summary = json.loads((out / "depth.json").read_text())
    assert summary["n_frames"] == 2 and summary["stereo_abs_rel"] < 0.015
    assert summary["fused_abs_rel"] == summary["stereo_abs_rel"]  # no monocular source given
    assert summary["mono_abs_rel"] is None and 0.4 < summary["fused_completeness"] <= 1
    assert [b["band_m"] for b in summary["bands"]] == [[1, 2], [2, 5], [5, 10], [10, 30]]
    assert (out / "depth_error_by_range.png").is_file()
    assert len(list((out / "depth-errors").glob("*.png"))) == 4
    wrong = CliRunner().invoke(
        app,
        [
            "eval-depth",
            "--drop",
            str(drop),
            "--truth",
            str(tmp_path),
            "--store",
            str(store),
            "--json",
            str(out / "x.json"),
        ],
    )
    assert wrong.exit_code == 2 and "options.json" in wrong.output


# a run of the depth stage whose native code dies (SIGSEGV) on one pair, as SGBM once did
_CRASHING_RUN = """
import ctypes, json, sys
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import open_store
from roverpipeline.tasks import depth

store_uri, inputs, doomed = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
frame_rows = depth._frame_rows

def crashing(conf, pair, *args):
    if pair[0]["pair_id"] == doomed:
        ctypes.string_at(0)  # a read of address 0: the process dies as a native library's would
    return frame_rows(conf, pair, *args)

depth._frame_rows = crashing
inputs = {name: ArtifactRef.from_dict(ref) for name, ref in inputs.items()}
depth.stage.execute(depth.DepthConfig(method="stereo"), inputs, open_store(store_uri))
"""


def test_a_pair_the_stage_died_on_is_quarantined_by_the_next_run(staged, tmp_path, monkeypatch):
    """A native crash ends the process with nothing committed; the next run leaves the pair
    it died on out, with a quarantine row that names it, and maps every other pair."""
    store, inputs = staged
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    pair_ids = sorted({r["pair_id"] for r in store.read_table(inputs["pairs"]).to_pylist()})
    doomed = pair_ids[0]
    refs = json.dumps({name: ref.to_dict() for name, ref in inputs.items()})
    command = [sys.executable, "-c", _CRASHING_RUN, store.uri, refs, doomed]
    died = subprocess.run(command, capture_output=True, check=False)
    assert died.returncode == -signal.SIGSEGV
    conf = depth.DepthConfig(method="stereo")
    assert not store.exists(depth.STAGE, depth.key(conf, inputs, store))  # nothing committed
    result = depth.stage.execute(conf, inputs, store)
    assert result.counts["pairs_native_crash"] == 1
    mapped = {r["pair_id"] for r in store.read_table(result.outputs["depth"]).to_pylist()}
    assert mapped == set(pair_ids) - {doomed}
    (row,) = read_quarantine(store).to_pylist()
    assert (row["item"], row["stage"], row["code"]) == (doomed, "depth", "native_crash")
    assert list((tmp_path / "cache").rglob("*.json")) == []  # committed: nothing owed
    assert depth.stage.execute(conf, inputs, store).reused
