"""Stage 3, detect: the YOLO detector (ONNX, onnxruntime) on both enhanced images of each pair.

Reads an `enhanced` artifact file by file (one chunk of images in memory at a time), runs
the two images of a pair as one batch, pairs side by side (a one-thread onnxruntime session
each), and writes a `detections` artifact in the pairs' order, a chunk of pairs per write.
The model is identified by its sha256, which is part of the key and of every row: a new
model gives new detections, the same model finds them committed.
"""

from __future__ import annotations

from contextlib import closing
from dataclasses import asdict, dataclass, field, replace
from queue import SimpleQueue

import pyarrow as pa

from roverpipeline.schemas import DETECTIONS, ArtifactRef, artifact_key
from roverpipeline.storage import IMAGE_PARTITIONS, ArtifactStore
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.readers import decode_image, model_sha256, pairs_of
from roverpipeline.tasks.workers import ordered_map
from rovervision.detect import Detector, DetectorConfig
from rovervision.shipped import DETECTOR, shipped_model

STAGE = "detect"
STAGE_VERSION = 2  # 2: boxes of non-square frames mapped back per axis
_CARRIED = ("pair_id", "side", "product_id", "version", "mission", "instrument", "acquisition_date")


@dataclass(frozen=True)
class DetectConfig:
    """The model (a path; its sha256 is what enters the key), the detector's thresholds and
    threads, pairs per chunk. A batch run has the machine's two cores to itself: the stage
    runs `detector.threads` pairs side by side, each on a one-thread session of its own,
    which uses the cores better than one pair on a two-thread session (the pre- and
    post-processing run beside the network) and gives the same detections; onboard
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
    params = conf.key_params(model_sha256(conf.model))
    return artifact_key(STAGE, STAGE_VERSION, params, [inputs["enhanced"].key])


def _result(detections: ArtifactRef, *, reused: bool) -> StageResult:
    return StageResult({"detections": detections}, {"detections": detections.rows}, reused)


def run(
    conf: DetectConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """Detect objects in the enhanced pairs; returns at once if this was done before."""
    enhanced = inputs["enhanced"]
    if store.exists(STAGE, output_key):
        return _result(store.ref(STAGE, output_key), reused=True)
    sha256 = model_sha256(conf.model)
    params = conf.key_params(sha256)
    # a session for each pair run at once: runs of one session side by side wait on each other
    detectors: SimpleQueue[Detector] = SimpleQueue()
    for _ in range(max(1, conf.detector.threads)):
        detectors.put(Detector(conf.model, replace(conf.detector, threads=1)))
    total = store.manifest(enhanced).rows // 2

    def detect_pair(pair: list[dict]) -> list[dict]:
        images = [decode_image(image) for image in pair]
        detector = detectors.get()
        try:
            found = detector.detect(images)
        finally:
            detectors.put(detector)
        return _rows(pair, found, sha256)

    with (
        store.writer(
            STAGE,
            DETECTIONS,
            stage_version=STAGE_VERSION,
            params=params,
            inputs=[enhanced],
            partition_by=IMAGE_PARTITIONS,
        ) as out,
        closing(
            ordered_map(detect_pair, pairs_of(store, enhanced, _CARRIED), conf.detector.threads)
        ) as found,
    ):
        rows: list[dict] = []
        done = 0
        for pair_rows in found:
            rows += pair_rows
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
