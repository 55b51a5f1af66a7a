"""Stage 3, detect: the YOLO detector (ONNX, onnxruntime) on both enhanced images of each pair.

Reads an `enhanced` artifact file by file (one chunk of PNGs in memory at a time), runs
the two images of a pair as one batch, and writes a `detections` artifact, a chunk of
pairs per write. The model is identified by its sha256, which is part of the key and of
every row: a new model gives new detections, the same model finds them committed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import pyarrow as pa
from prefect import task

from rovervision.detect import NMS_IOU, Detector, DetectorConfig
from rovervision.onnx_session import file_sha256
from rovervision.shipped import DETECTOR, shipped_model
from schemas import DETECTIONS, ArtifactRef, artifact_key
from storage import IMAGE_PARTITIONS, ArtifactStore, open_store
from tasks.caching import committed_cache_key
from tasks.progress import report_progress
from tasks.retry import failed_on_io
from tasks.stage_inputs import decode_image, pairs_of

STAGE = "detect"
STAGE_VERSION = 2  # 2: boxes of non-square frames mapped back per axis
_CARRIED = ("pair_id", "side", "product_id", "version", "mission", "instrument", "acquisition_date")


@dataclass(frozen=True)
class DetectConfig:
    """The model (a path; its sha256 is what enters the key), thresholds, pairs per chunk."""

    model: str = field(default_factory=lambda: str(shipped_model(DETECTOR)))
    score_threshold: float = 0.25
    iou_threshold: float = NMS_IOU
    max_detections: int = 300
    threads: int = 2
    chunk_pairs: int = 16

    def key_params(self, model_sha256: str) -> dict:
        """What decides the detections: the model's bytes and the thresholds."""
        params = asdict(self)
        del params["model"], params["threads"]
        return {**params, "model_sha256": model_sha256}

    def detector_config(self) -> DetectorConfig:
        return DetectorConfig(
            self.score_threshold, self.iou_threshold, self.max_detections, self.threads
        )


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


def detect_key(conf: DetectConfig, enhanced: ArtifactRef) -> str:
    """The detections artifact key for this model file, thresholds and input."""
    params = conf.key_params(file_sha256(Path(conf.model)))
    return artifact_key(STAGE, STAGE_VERSION, params, [enhanced.key])


def run(
    conf: DetectConfig,
    enhanced: ArtifactRef,
    store: ArtifactStore,
    progress: Callable[[int, int], None] | None = None,
) -> ArtifactRef:
    """Detect objects in the pairs of `enhanced`; returns at once if this was done before."""
    sha256 = file_sha256(Path(conf.model))
    params = conf.key_params(sha256)
    key = artifact_key(STAGE, STAGE_VERSION, params, [enhanced.key])
    if store.exists(STAGE, key):
        return store.ref(STAGE, key)
    detector = Detector(conf.model, conf.detector_config())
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
    return out.ref


def _cache_key(context, parameters: dict) -> str:
    """The detections artifact key (tasks.caching)."""
    key = detect_key(
        DetectConfig(**parameters["conf"]), ArtifactRef.from_dict(parameters["enhanced"])
    )
    return committed_cache_key(context, STAGE, key, parameters["store_uri"])


@task(
    name="detect",
    cache_key_fn=_cache_key,
    persist_result=True,
    retries=2,
    retry_delay_seconds=[2, 10],
    retry_condition_fn=failed_on_io,
)
def detect(conf: dict, enhanced: dict, store_uri: str) -> dict:
    """Prefect task: the detector on the enhanced pairs; returns the detections reference."""
    ref = run(
        DetectConfig(**conf),
        ArtifactRef.from_dict(enhanced),
        open_store(store_uri),
        report_progress(STAGE),
    )
    return ref.to_dict()
