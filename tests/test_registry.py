"""The model registry: ONNX bytes with card and metrics, by rig and sha256, checked on read."""

from __future__ import annotations

import hashlib
import re
from datetime import datetime, timezone

import pyarrow as pa
import pytest

import rovervision
from roverpipeline.schemas import MODEL_REGISTRY, ModelInfo, RegisteredModel
from roverpipeline.storage import ArtifactStore, IntegrityError, ModelRegistry

ONNX = b"\x08\x07\x12\x07pytorch" + bytes(range(256))
SHA = hashlib.sha256(ONNX).hexdigest()
RIG = "rig-4f2a9c"
CARD = "# Distance ANN\n\n4 -> 128 -> 64 -> 16 -> 3, trained on 10k synthetic pairs.\n"
METRICS = {"mae_m": 0.042, "p95_m": 0.13, "pairs": 10000}


def register(
    registry: ModelRegistry,
    onnx: bytes = ONNX,
    rig_id: str = RIG,
    name: str = "distance-ann",
    card: str = CARD,
) -> str:
    return registry.register(onnx, name=name, rig_id=rig_id, card=card, metrics=METRICS)


def test_registered_model_reads_back_whole(store: ArtifactStore) -> None:
    registry = ModelRegistry(store)
    before = datetime.now(timezone.utc)
    assert register(registry) == SHA
    model = registry.get(SHA)
    assert isinstance(model, RegisteredModel)
    assert (model.onnx, model.sha256, model.name, model.rig_id, model.card) == (
        ONNX,
        SHA,
        "distance-ann",
        RIG,
        CARD,
    )
    assert model.metrics == {"mae_m": 0.042, "p95_m": 0.13, "pairs": 10000.0}
    assert model.code_version == rovervision.__version__
    assert model.onnx_bytes == len(ONNX)
    assert before <= model.created <= datetime.now(timezone.utc)
    assert registry.get(SHA, rig_id=RIG) == model


def test_model_is_one_parquet_row_under_its_rig_named_by_its_sha(store: ArtifactStore) -> None:
    register(ModelRegistry(store))
    assert store.list_files("models") == [f"models/{RIG}/{SHA}.parquet"]
    table = store.read_file(f"models/{RIG}/{SHA}.parquet", "model_registry")
    assert table.num_rows == 1
    assert table.schema.equals(MODEL_REGISTRY.schema)
    assert table.schema.metadata == MODEL_REGISTRY.metadata


def test_registering_again_changes_nothing(store: ArtifactStore) -> None:
    registry = ModelRegistry(store)
    register(registry)
    first = registry.get(SHA)
    assert register(registry) == SHA
    assert registry.get(SHA) == first


def test_same_bytes_with_another_description_are_refused(store: ArtifactStore) -> None:
    registry = ModelRegistry(store)
    register(registry)
    with pytest.raises(ValueError, match=f"model {SHA} is registered as 'distance-ann'"):
        register(registry, card="# another card\n")


def test_list_models_by_rig_without_their_bytes(store: ArtifactStore) -> None:
    registry = ModelRegistry(store)
    other = register(registry, onnx=ONNX + b"retrained", name="distance-ann-2")
    elsewhere = register(registry, onnx=ONNX + b"other rig", rig_id="rig-0000aa")
    register(registry)
    every = registry.list_models()
    assert sorted(info.sha256 for info in every) == sorted([SHA, other, elsewhere])
    assert all(type(info) is ModelInfo for info in every)
    assert [info.created for info in every] == sorted(info.created for info in every)
    assert {info.sha256 for info in registry.list_models(RIG)} == {SHA, other}
    assert [info.name for info in registry.list_models("rig-0000aa")] == ["distance-ann"]
    assert registry.list_models("rig-unknown") == []


def test_the_same_bytes_for_two_rigs_need_the_rig_to_be_named(store: ArtifactStore) -> None:
    registry = ModelRegistry(store)
    register(registry)
    register(registry, rig_id="rig-0000aa")
    with pytest.raises(LookupError, match="several rigs"):
        registry.get(SHA)
    assert registry.get(SHA, rig_id="rig-0000aa").rig_id == "rig-0000aa"


def test_bytes_that_do_not_match_their_sha256_are_refused(store: ArtifactStore) -> None:
    registry = ModelRegistry(store)
    register(registry)
    path = f"models/{RIG}/{SHA}.parquet"
    row = store.read_file(path, "model_registry").to_pylist()[0]
    forged = pa.Table.from_pylist([{**row, "onnx": ONNX[:-1] + b"!"}], schema=MODEL_REGISTRY.schema)
    store.put_file(path, forged, MODEL_REGISTRY)
    with pytest.raises(IntegrityError, match=re.escape(f"{path}: ONNX bytes hash to")):
        registry.get(SHA)


@pytest.mark.parametrize(
    ("sha256", "rig_id", "error", "message"),
    [
        ("0" * 64, None, LookupError, "no model 0000"),
        ("0" * 64, RIG, LookupError, f"for rig '{RIG}'"),
        ("ABC", None, ValueError, "not a lowercase hex sha256"),
        (SHA, "../rigs", ValueError, "rig id '../rigs' must match"),
    ],
)
def test_get_explains_what_is_missing_or_malformed(
    store: ArtifactStore, sha256: str, rig_id: str | None, error: type, message: str
) -> None:
    with pytest.raises(error, match=re.escape(message)):
        ModelRegistry(store).get(sha256, rig_id=rig_id)


@pytest.mark.parametrize(
    ("onnx", "options", "error"),
    [
        (b"", {}, TypeError),
        ("text", {}, TypeError),
        (ONNX, {"metrics": {"mae": "low"}}, TypeError),
        (ONNX, {"metrics": {"ok": True}}, TypeError),
        (ONNX, {"name": ""}, ValueError),
        (ONNX, {"rig_id": "a/b"}, ValueError),
    ],
)
def test_register_refuses_malformed_input(
    store: ArtifactStore, onnx: object, options: dict, error: type
) -> None:
    arguments = {"name": "m", "rig_id": RIG, "card": "", "metrics": {}, **options}
    with pytest.raises(error):
        ModelRegistry(store).register(onnx, **arguments)  # type: ignore[arg-type]


def test_the_promotion_gate_keeps_the_better_model(store: ArtifactStore) -> None:
    registry = ModelRegistry(store)
    first = register(registry)
    other = register(registry, onnx=ONNX + b"2")
    third = register(registry, onnx=ONNX + b"3")
    assert registry.current(RIG, "distance-ann") is None
    assert registry.promote_if_better(first, RIG, "distance-ann", "median_cm", 0.30, None)
    with pytest.raises(ValueError, match="score the current"):
        registry.promote_if_better(other, RIG, "distance-ann", "median_cm", 0.2, None)
    assert not registry.promote_if_better(other, RIG, "distance-ann", "median_cm", 0.31, 0.30)
    assert registry.current(RIG, "distance-ann")["sha256"] == first  # the worse one waits
    assert registry.promote_if_better(third, RIG, "distance-ann", "median_cm", 0.25, 0.30)
    current = registry.current(RIG, "distance-ann")
    assert (current["sha256"], current["previous"], current["value"]) == (third, first, 0.25)
    assert not registry.promote_if_better(third, RIG, "distance-ann", "median_cm", 0.1, 0.25)
    assert len(registry.list_models(RIG)) == 3  # pointers are not models
    with pytest.raises(LookupError):
        registry.promote_if_better("0" * 64, RIG, "distance-ann", "median_cm", 0.0, 0.25)
