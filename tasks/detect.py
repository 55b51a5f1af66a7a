"""Stage 3, detect: the YOLO detector (ONNX, onnxruntime) on both enhanced images of each pair.

Reads an `enhanced` artifact file by file (one chunk of PNGs in memory at a time), runs
the two images of a pair as one batch, and writes a `detections` artifact, a chunk of
pairs per write. The model is identified by its sha256, which is part of the key and of
every row: a new model gives new detections, the same model finds them committed.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa

from rovervision.detect import Detector, DetectorConfig
from rovervision.onnx_session import file_sha256
from rovervision.shipped import DETECTOR, shipped_model
from schemas import DETECTIONS, ArtifactRef, artifact_key
from storage import IMAGE_PARTITIONS, ArtifactStore
from tasks._stage import Inputs, Progress, Stage, StageResult
from tasks.stage_inputs import decode_image, pairs_of

STAGE = "detect"
STAGE_VERSION = 2  # 2: boxes of non-square frames mapped back per axis
_CARRIED = ("pair_id", "side", "product_id", "version", "mission", "instrument", "acquisition_date")


@dataclass(frozen=True)
class DetectConfig:
    """The model (a path; its sha256 is what enters the key), the detector's thresholds and
    threads, pairs per chunk. A batch run has the machine's two cores to itself; onboard
    (rovervision.perceive) the detector runs on one."""

    model: str = field(default_factory=lambda: str(shipped_model(DETECTOR)))
    detector: DetectorConfig = field(default_factory=lambda: DetectorConfig(threads=2))
    chunk_pairs: int = 16

    def key_params(self, model_sha256: str) -> dict:
        """What decides the detections: the model's bytes and the thresholds."""
        thresholds = asdict(self.detector)
        del thresholds["threads"]
        return {**thresholds, "chunk_pairs": self.chunk_pairs, "model_sha256": model_sha256}


def _rows(pair: list[dict], found: list, sha256: str) -> list[dict]:
    rows = []
    for image, detections in zip(pair, found, strict=True):
        carried = {name: image[name] for name in _CARRIED}
        for index, det in enumerate(detections):
            rows.append(
                {
                    **carried,
                    "detection": index,
                    "class": det.cls,
                    "score": det.score,
                    "x0": det.x0,
                    "y0": det.y0,
                    "x1": det.x1,
                    "y1": det.y1,
                    "model_sha256": sha256,
                }
            )
    return rows


def key(conf: DetectConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The detections artifact key for this model file, thresholds and enhanced pairs."""
    params = conf.key_params(file_sha256(Path(conf.model)))
    return artifact_key(STAGE, STAGE_VERSION, params, [inputs["enhanced"].key])


def _result(detections: ArtifactRef, *, reused: bool) -> StageResult:
    return StageResult({"detections": detections}, {"detections": detections.rows}, reused)


def run(
    conf: DetectConfig, inputs: Inputs, store: ArtifactStore, progress: Progress | None = None
) -> StageResult:
    """Detect objects in the enhanced pairs; returns at once if this was done before."""
    enhanced = inputs["enhanced"]
    sha256 = file_sha256(Path(conf.model))
    params = conf.key_params(sha256)
    detections_key = artifact_key(STAGE, STAGE_VERSION, params, [enhanced.key])
    if store.exists(STAGE, detections_key):
        return _result(store.ref(STAGE, detections_key), reused=True)
    detector = Detector(conf.model, conf.detector)
    total = store.manifest(enhanced).rows // 2
    with store.writer(
        STAGE,
        DETECTIONS,
        stage_version=STAGE_VERSION,
        params=params,
        inputs=[enhanced],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        rows: list[dict] = []
        done = 0
        for pair in pairs_of(store, enhanced):
            rows += _rows(pair, detector.detect([decode_image(image) for image in pair]), sha256)
            done += 1
            if done % conf.chunk_pairs == 0:
                out.write(pa.Table.from_pylist(rows, schema=DETECTIONS.schema))
                rows = []
                if progress:
                    progress(done, total)
        out.write(pa.Table.from_pylist(rows, schema=DETECTIONS.schema))
        if progress:
            progress(done, total)
    return _result(out.ref, reused=False)


stage = Stage(STAGE, DetectConfig, ("enhanced",), run, key)
