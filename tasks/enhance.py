"""Stage 2, enhance: CLAHE on both images of every new pair, stored as PNG bytes.

Reads the pairs artifact of an ingest run, finds each image through the products ever
ingested (a pair may join a new image to an earlier one), and writes one `enhanced`
artifact, chunk by chunk of pairs, with the CLAHE parameters in every row and in the key.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import pyarrow as pa

from rovervision.enhance import clahe
from schemas import (
    ENHANCED,
    QUARANTINE,
    ArtifactRef,
    QuarantineEntry,
    artifact_key,
    entries_to_table,
)
from storage import IMAGE_PARTITIONS, ArtifactStore
from storage.drops import read_uri
from tasks._stage import Inputs, Progress, Stage, StageResult

STAGE = "enhance"
STAGE_VERSION = 1


@dataclass(frozen=True)
class EnhanceConfig:
    """CLAHE parameters (part of the artifact key) and pairs per chunk."""

    clip_limit: float = 2.0
    tiles_x: int = 8
    tiles_y: int = 8
    chunk_pairs: int = 16


def _sources(store: ArtifactStore) -> dict[tuple[str, int], dict]:
    """(product id, version) -> its products row, over every ingest run."""
    rows = {}
    for manifest in store.catalog("products").to_pylist():
        columns = [
            "product_id",
            "version",
            "source_uri",
            "mission",
            "instrument",
            "acquisition_date",
        ]
        for row in store.read_table(
            store.ref("products", manifest["key"]), columns=columns
        ).to_pylist():
            rows[(row["product_id"], row["version"])] = row
    return rows


def _grey(data: bytes, uri: str) -> np.ndarray:
    if not uri.lower().endswith(".png"):
        raise ValueError(f"{uri}: enhance reads PNG products only")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{uri}: the PNG no longer decodes")
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def key(conf: EnhanceConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The enhanced artifact's key: the CLAHE parameters and the pairs."""
    return artifact_key(STAGE, STAGE_VERSION, asdict(conf), [inputs["pairs"].key])


def _result(enhanced: ArtifactRef, *, reused: bool) -> StageResult:
    return StageResult({"enhanced": enhanced}, {"images_enhanced": enhanced.rows}, reused)


def run(
    conf: EnhanceConfig, inputs: Inputs, store: ArtifactStore, progress: Progress | None = None
) -> StageResult:
    """Enhance the images of the pairs; returns at once if this was done before."""
    pairs = inputs["pairs"]
    params = asdict(conf)
    enhanced_key = key(conf, inputs, store)
    if store.exists(STAGE, enhanced_key):
        return _result(store.ref(STAGE, enhanced_key), reused=True)
    pair_rows = store.read_table(pairs).to_pylist()
    sources = _sources(store) if pair_rows else {}
    entries: list[QuarantineEntry] = []
    with store.writer(
        STAGE,
        ENHANCED,
        stage_version=STAGE_VERSION,
        params=params,
        inputs=[pairs],
        partition_by=IMAGE_PARTITIONS,
    ) as out:
        for start in range(0, len(pair_rows), conf.chunk_pairs):
            rows = []
            for pair in pair_rows[start : start + conf.chunk_pairs]:
                for side in ("left", "right"):
                    product = sources[(pair[f"{side}_product_id"], pair[f"{side}_version"])]
                    try:
                        image = _grey(read_uri(product["source_uri"]), product["source_uri"])
                    except ValueError as err:
                        entries.append(
                            QuarantineEntry(
                                product["source_uri"], STAGE, "unsupported_image", str(err)
                            )
                        )
                        continue
                    enhanced = clahe(image, conf.clip_limit, (conf.tiles_x, conf.tiles_y))
                    rows.append(
                        {
                            "pair_id": pair["pair_id"],
                            "side": side,
                            "product_id": product["product_id"],
                            "version": product["version"],
                            "width": image.shape[1],
                            "height": image.shape[0],
                            "clip_limit": conf.clip_limit,
                            "tiles_x": conf.tiles_x,
                            "tiles_y": conf.tiles_y,
                            "png": cv2.imencode(".png", enhanced)[1].tobytes(),
                            "mission": product["mission"],
                            "instrument": product["instrument"],
                            "acquisition_date": product["acquisition_date"],
                        }
                    )
            out.write(pa.Table.from_pylist(rows, schema=ENHANCED.schema))
            if progress:
                progress(min(start + conf.chunk_pairs, len(pair_rows)), len(pair_rows))
        if not pair_rows:
            out.write(pa.Table.from_pylist([], schema=ENHANCED.schema))
        if entries:
            store.put_file(
                f"quarantine/{STAGE}/{enhanced_key}.parquet", entries_to_table(entries), QUARANTINE
            )
    return _result(out.ref, reused=False)


stage = Stage(STAGE, EnhanceConfig, ("pairs",), run, key)
