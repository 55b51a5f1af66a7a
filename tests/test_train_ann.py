"""The distance network: both variants train on a CAHV-labelled training set, export to
ONNX with their metadata, and serve through onnxruntime as a triangulation method."""

from __future__ import annotations

import numpy as np
import pytest

from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks import enhance, ingest, training_set
from rovervision.distance_net import DistanceNetwork
from rovervision.onnx_session import file_sha256

torch = pytest.importorskip("torch", reason="training needs the [train] extra")
pytest.importorskip("onnx")

from roverpipeline.training.ann_data import Split, load_training_data
from roverpipeline.training.train_ann import AnnConfig, train_ann


class _Handle:
    """Where the fixture's training set lives, for the flow test."""

    store = None
    ref = None


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ann")
    generate(root / "drop", SynthOptions(sites=1, frames=4, seed=13))
    store = open_store(str(root / "store"))
    made = {"drop": str(root / "drop"), "truth": str(root / "drop" / "truth")}
    for module, conf in (
        (ingest, ingest.IngestConfig()),
        (enhance, enhance.EnhanceConfig()),
        (training_set, training_set.TrainingSetConfig()),
    ):
        made |= module.stage.execute(conf, made, store).outputs
    ref = made["training_set"]
    loaded = load_training_data(store, ref)
    pixels = np.concatenate([s.pixels for s in loaded.splits.values()])
    xyz = np.concatenate([s.xyz for s in loaded.splits.values()])
    cut = int(0.8 * len(xyz))  # four pairs may leave a split empty: cut by keypoint here
    _Handle.store, _Handle.ref = store, ref
    return loaded, Split(pixels[:cut], xyz[:cut]), Split(pixels[cut:], xyz[cut:])


@pytest.mark.slow
def test_paper_network_learns_distances_and_exports(data, tmp_path):
    data, train, val = data
    conf = AnnConfig(max_epochs=60, patience=10)
    result = train_ann(conf, train, val, data.rig, data.rig_id, tmp_path / "paper.onnx")
    assert result.metadata["variant"] == "paper" and result.metadata["rig_id"] == data.rig_id
    network = DistanceNetwork(result.onnx)
    assert network.rig_id == data.rig_id and network.name == "network"
    predicted, miss = network.points(train.pixels[:, :2], train.pixels[:, 2:])
    assert miss is None and predicted.shape == train.xyz.shape
    start = np.mean(np.abs(train.xyz - train.xyz.mean(axis=0)))  # predicting the mean
    assert np.mean(np.abs(predicted - train.xyz)) < 0.5 * start
    far = network.beyond_training(np.array([[100.0, 0.0, 0.0]]), data.rig.left.center)
    assert far.tolist() == [True]  # flagged, not capped


def test_physics_network_starts_from_the_geometry(data, tmp_path):
    data, train, val = data
    conf = AnnConfig(variant="physics", max_epochs=3, patience=2)
    result = train_ann(conf, train, val, data.rig, data.rig_id, tmp_path / "physics.onnx")
    network = DistanceNetwork(result.onnx)
    predicted = network.predict(train.pixels[:, :2], train.pixels[:, 2:])
    error = np.linalg.norm(predicted - train.xyz, axis=1)
    assert np.median(error) < 0.005  # the analytic prior: half a centimetre at most


def test_unknown_variants_and_non_networks_are_refused(tmp_path, data):
    loaded, train, _ = data
    with pytest.raises(ValueError, match="unknown variant 'big'"):
        AnnConfig(variant="big")
    empty = Split(np.zeros((0, 4)), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="validation split is empty"):
        train_ann(AnnConfig(), train, empty, loaded.rig, loaded.rig_id, tmp_path / "x.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.onnx"):
        DistanceNetwork(junk)


def test_flow_registers_promotes_once_and_writes_cards(prefect_server, data, tmp_path):
    import pyarrow as pa

    from roverpipeline.flows.train_ann import train_networks
    from roverpipeline.schemas import TRAINING_SET
    from roverpipeline.storage import IMAGE_PARTITIONS, ModelRegistry

    loaded, _, _ = data
    store = _Handle.store
    rows = store.read_table(_Handle.ref).to_pylist()
    order = sorted({r["pair_id"] for r in rows})  # four pairs: two train, one val, one test
    splits = dict(zip(order, ["train", "train", "val", "test"], strict=True))
    for row in rows:
        row["split"] = splits[row["pair_id"]]
    with store.writer(
        "training_set",
        TRAINING_SET,
        stage_version=1,
        params={"splits": "by sorted pair id"},
        inputs=store.manifest(_Handle.ref).inputs,
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        out.write(pa.Table.from_pylist(rows, schema=TRAINING_SET.schema))
    run = {"store": store.uri, "training_set": out.ref.key, "out": str(tmp_path)}
    first = train_networks(**run, variants=("physics",))
    second = train_networks(**run, variants=("physics",))
    trained = first["physics"]
    assert trained["promoted"] and not second["physics"]["promoted"]  # same bytes: no change
    current = ModelRegistry(_Handle.store).current(loaded.rig_id, "distance-physics")
    assert current["sha256"] == trained["sha256"]
    card = (tmp_path / "distance-physics.md").read_text()
    assert card.startswith("# distance-physics")
    assert file_sha256(tmp_path / "distance-physics.onnx") in card  # as tests/test_models.py asks
    assert (tmp_path / "distance-physics.eval.json").is_file()


def test_inverse_depth_output_holds_near_and_far_points_alike(data, tmp_path):
    """The paper network's inverse-depth output (its default) starts from the least-squares
    fit of its quadratic features, so after a few epochs on a tiny set the median range error,
    near and far, is a small inverse-depth step from the CAHV labels; the metres output trained
    as long is far coarser. The graph takes raw pixels and gives metres either way."""
    loaded, train, val = data
    conf = AnnConfig(max_epochs=3, patience=2)
    assert (conf.output, conf.lr) == ("inverse-depth", 1e-4)
    assert (AnnConfig(variant="physics").output, AnnConfig(output="xyz").lr) == ("xyz", 1e-3)
    origin = loaded.rig.left.center
    label_range = np.linalg.norm(val.xyz - origin, axis=1)
    errors = {}
    for output in ("inverse-depth", "xyz"):
        path = tmp_path / f"{output}.onnx"
        result = train_ann(
            AnnConfig(output=output, max_epochs=3, patience=2),
            train,
            val,
            loaded.rig,
            loaded.rig_id,
            path,
        )
        network = DistanceNetwork(path)
        assert result.metadata["variant"] == "paper" and network.rig_id == loaded.rig_id
        assert f'"output": "{output}"' in result.metadata["config"]
        predicted = network.predict(val.pixels[:, :2], val.pixels[:, 2:])
        range_error = np.abs(np.linalg.norm(predicted - origin, axis=1) - label_range)
        errors[output] = range_error / label_range**2  # an inverse-depth step, 1/m
    assert label_range.max() > 5.0  # far points are in the set
    # 3e-4 / m is a tenth of a pixel of disparity for the Pragyan rig (f B about 350 px m)
    far = label_range > 3.0
    assert np.median(errors["inverse-depth"]) < 2e-4
    assert np.median(errors["inverse-depth"][far]) < 3e-4
    assert np.median(errors["xyz"]) > 10 * np.median(errors["inverse-depth"])


def test_outputs_other_than_the_variants_are_refused():
    with pytest.raises(ValueError, match="unknown output 'depth'"):
        AnnConfig(output="depth")
    with pytest.raises(ValueError, match="paper network's only"):
        AnnConfig(variant="physics", output="inverse-depth")
