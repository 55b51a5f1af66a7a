"""Stage 2, enhance: CLAHE on both images of every new pair, stored as PNG bytes.

Reads the pairs artifact of an ingest run, finds each image through the products ever
ingested (a pair may join a new image to an earlier one), and writes one `enhanced`
artifact, chunk by chunk of pairs, with the CLAHE parameters in every row and in the key.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import pyarrow as pa
from prefect import task

from rovervision.enhance import clahe
from schemas import (
    ENHANCED,
    QUARANTINE,
    ArtifactRef,
    QuarantineEntry,
    artifact_key,
    entries_to_table,
)
from storage import IMAGE_PARTITIONS, ArtifactStore, open_store
from storage.drops import read_uri
from tasks.caching import committed_cache_key
from tasks.progress import report_progress
from tasks.retry import failed_on_io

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


def run(
    conf: EnhanceConfig,
    pairs: ArtifactRef,
    store: ArtifactStore,
    progress: Callable[[int, int], None] | None = None,
) -> ArtifactRef:
    """Enhance the images of `pairs`; returns at once if this was done before."""
    params = asdict(conf)
    key = artifact_key(STAGE, STAGE_VERSION, params, [pairs.key])
    if store.exists(STAGE, key):
        return store.ref(STAGE, key)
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
                f"quarantine/{STAGE}/{key}.parquet", entries_to_table(entries), QUARANTINE
            )
    return out.ref


def _cache_key(context, parameters: dict) -> str:
    """The enhanced artifact key (tasks.caching)."""
    conf = EnhanceConfig(**parameters["conf"])
    pairs = ArtifactRef.from_dict(parameters["pairs"])
    key = artifact_key(STAGE, STAGE_VERSION, asdict(conf), [pairs.key])
    return committed_cache_key(context, STAGE, key, parameters["store_uri"])


@task(
    name="enhance",
    cache_key_fn=_cache_key,
    persist_result=True,
    retries=2,
    retry_delay_seconds=[2, 10],
    retry_condition_fn=failed_on_io,
)
def enhance(conf: dict, pairs: dict, store_uri: str) -> dict:
    """Prefect task: CLAHE on the pairs of an ingest run; returns the enhanced artifact's reference."""
    ref = run(
        EnhanceConfig(**conf),
        ArtifactRef.from_dict(pairs),
        open_store(store_uri),
        report_progress(STAGE),
    )
    return ref.to_dict()
