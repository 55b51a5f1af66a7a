"""The stage contract (tasks/_stage.py): configs cross into tasks as JSON and come back whole,
results keep their references, a stage names the inputs it lacks, and the layering holds."""

from __future__ import annotations

import ast
import errno
import re
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pytest

import roverpipeline.tasks
from roverpipeline.schemas import ArtifactRef
from roverpipeline.tasks import (
    depth,
    detect,
    enhance,
    export,
    ingest,
    match,
    training_set,
    triangulate,
)
from roverpipeline.tasks._stage import Stage, StageResult, config_from_dict, failed_on_io
from rovervision.detect import DetectorConfig
from rovervision.match import MatchConfig
from rovervision.training_set import LabelConfig

STAGES = (ingest, enhance, detect, match, triangulate, training_set, depth, export)


@pytest.mark.parametrize("module", STAGES, ids=lambda m: m.__name__)
def test_every_stage_is_a_stage_with_a_config_key_and_run(module):
    assert isinstance(module.stage, Stage)
    assert module.stage.run is module.run and module.stage.key is module.key
    assert module.stage.task.name == module.STAGE
    conf = module.stage.config()
    assert config_from_dict(module.stage.config, asdict(conf)) == conf


def test_nested_core_configs_come_back_as_configs():
    conf = detect.DetectConfig(model="m.onnx", detector=DetectorConfig(score_threshold=0.1))
    back = config_from_dict(detect.DetectConfig, asdict(conf))
    assert back == conf and isinstance(back.detector, DetectorConfig)
    conf = match.MatchStageConfig(match=MatchConfig(min_matches=6), chunk_pairs=3)
    assert config_from_dict(match.MatchStageConfig, asdict(conf)).match.min_matches == 6
    conf = training_set.TrainingSetConfig(label=LabelConfig(grid=8))
    assert config_from_dict(training_set.TrainingSetConfig, asdict(conf)).label.grid == 8


def test_a_config_with_a_field_it_does_not_have_is_refused():
    with pytest.raises(TypeError, match="no field.*colour"):
        config_from_dict(enhance.EnhanceConfig, {"clip_limit": 2.0, "colour": "red"})


def test_stage_configs_hold_the_core_configs_instead_of_copying_them():
    assert detect.DetectConfig().detector.score_threshold == DetectorConfig().score_threshold
    assert match.MatchStageConfig().match == MatchConfig()
    assert training_set.TrainingSetConfig().label == LabelConfig()


def test_the_key_params_are_the_flat_fields_artifact_keys_were_made_from():
    """Keys of stores written before the configs were nested must not change."""
    assert match.MatchStageConfig().key_params() == {**asdict(MatchConfig()), "chunk_pairs": 16}
    params = training_set.label_params(LabelConfig(), "p", None)
    assert params == {**asdict(LabelConfig()), "pair_id": "p", "truth": None}
    params = detect.DetectConfig().key_params("abc")
    assert "threads" not in params and params["model_sha256"] == "abc"
    assert params["score_threshold"] == 0.25 and params["chunk_pairs"] == 16


def test_a_result_survives_the_json_a_task_returns():
    ref = ArtifactRef("enhance", "k" * 32, "enhanced", 1, 6)
    result = StageResult({"enhanced": ref}, {"images_enhanced": 6}, reused=True)
    assert StageResult.from_dict(result.to_dict()) == result


def test_a_stage_names_the_inputs_no_stage_made():
    with pytest.raises(KeyError, match="match needs enhanced, detections"):
        match.stage(match.MatchStageConfig(), {"pairs": None}, "unused-store")


@dataclass
class _State:
    value: object = field(default=None)

    def result(self, raise_on_failure: bool = False):
        return self.value


def test_only_transient_io_errors_are_retried():
    assert failed_on_io(None, None, _State(ConnectionResetError(errno.ECONNRESET, "reset")))
    assert failed_on_io(None, None, _State(TimeoutError()))
    assert not failed_on_io(None, None, _State(OSError(errno.ENOSPC, "no space")))
    assert not failed_on_io(None, None, _State(ValueError("bad label")))


def test_the_core_imports_no_pipeline_storage_or_ground_tooling():
    """rovervision/ is what would fly: numpy, OpenCV and onnxruntime, nothing of the pipeline."""
    code = (
        "import sys, pkgutil, importlib, rovervision\n"
        "for m in pkgutil.walk_packages(rovervision.__path__, 'rovervision.'):\n"
        "    importlib.import_module(m.name)\n"
        "banned = ('prefect', 'pyarrow', 'roverpipeline', 'open3d', 'torch', 'transformers')\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & set(banned)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def _imported_modules(path: Path) -> set[str]:
    """Every module a source file imports, at its top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def test_no_stage_module_imports_another():
    """Stages read each other's artifacts through tasks/readers.py, never each other."""
    folder = Path(roverpipeline.tasks.__file__).parent
    stages = {
        f"roverpipeline.tasks.{path.stem}"
        for path in folder.glob("*.py")
        if re.search(r"^stage = Stage\(", path.read_text(), re.MULTILINE)
    }
    assert {
        "roverpipeline.tasks.depth",
        "roverpipeline.tasks.fuse",
        "roverpipeline.tasks.place",
        "roverpipeline.tasks.terrain",
    } <= stages
    crossing = {
        module: sorted(
            (_imported_modules(folder / f"{module.rsplit('.', 1)[1]}.py") & stages) - {module}
        )
        for module in stages
    }
    assert {module: found for module, found in crossing.items() if found} == {}


@dataclass(frozen=True)
class _CountedConfig:
    name: str = "counted"


def _counted_stage(calls: dict) -> Stage:
    """A stage whose key() counts its calls and whose run() records the key it was handed."""

    def key(conf, inputs, store) -> str:
        calls["key"] = calls.get("key", 0) + 1
        return "c" * 32

    def run(conf, inputs, store, output_key, progress=None) -> StageResult:
        calls["run_key"] = output_key
        return StageResult({}, {"runs": 1})

    return Stage("counted", _CountedConfig, ("drop",), run, key)


def test_a_flow_computes_each_stage_key_once_and_hands_it_to_run(prefect_server, tmp_path):
    """The cache key and the run share one key() call: a key that lists a drop or hashes a
    model is not paid for twice."""
    from prefect import flow

    calls: dict = {}
    stage = _counted_stage(calls)

    @flow
    def one_stage(store: str) -> dict:
        return stage(_CountedConfig(), {"drop": "unused"}, store).counts

    assert one_stage(str(tmp_path / "store")) == {"runs": 1}
    assert calls == {"key": 1, "run_key": "c" * 32}
    calls.clear()
    assert stage.execute(_CountedConfig(), {"drop": "unused"}, None).counts == {"runs": 1}
    assert calls == {"key": 1, "run_key": "c" * 32}
