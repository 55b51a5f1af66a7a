"""Stage 2, enhance: CLAHE on both images of every new pair, stored as raw pixels.

Reads the pairs artifact of an ingest run, finds each image through the products ever
ingested (a pair may join a new image to an earlier one), and writes one `enhanced`
artifact, chunk by chunk of pairs, with the CLAHE parameters in every row and in the key.
The images are read, decoded and enhanced on `threads` threads side by side (OpenCV lets
go of the GIL), in the pairs' order.
"""

from __future__ import annotations

from contextlib import closing
from dataclasses import asdict, dataclass
from functools import partial

import cv2
import numpy as np
import pyarrow as pa

from roverpipeline.schemas import (
    ENHANCED,
    QUARANTINE,
    ArtifactRef,
    QuarantineEntry,
    artifact_key,
    entries_to_table,
)
from roverpipeline.storage import IMAGE_PARTITIONS, ArtifactStore
from roverpipeline.storage.drops import read_uri
from roverpipeline.tasks._stage import Inputs, Progress, Stage, StageResult
from roverpipeline.tasks.readers import ENHANCE
from roverpipeline.tasks.workers import ordered_map
from rovervision.enhance import CLIP_LIMIT, TILES, clahe

STAGE = ENHANCE
STAGE_VERSION = 2  # 2: raw pixels (enhanced schema 2), not PNG
SIDES = ("left", "right")


@dataclass(frozen=True)
class EnhanceConfig:
    """CLAHE parameters and pairs per chunk (the artifact key), and the threads enhancing
    images side by side (not in the key: they change how fast, not what)."""

    clip_limit: float = CLIP_LIMIT
    tiles_x: int = TILES[0]
    tiles_y: int = TILES[1]
    chunk_pairs: int = 16
    threads: int = 2

    def key_params(self) -> dict:
        params = asdict(self)
        del params["threads"]
        return params


def _sources(store: ArtifactStore) -> dict[tuple[str, int], dict]:
    """(product id, version) -> its products row, over every ingest run."""
    rows = {}
    columns = ["product_id", "version", "source_uri", "mission", "instrument", "acquisition_date"]
    for manifest in store.catalog("products").to_pylist():
        ref = store.ref("products", manifest["key"])
        for row in store.read_table(ref, columns=columns).to_pylist():
            rows[(row["product_id"], row["version"])] = row
    return rows


def _grey(data: bytes, uri: str) -> np.ndarray:
    if not uri.lower().endswith(".png"):
        raise ValueError(f"{uri}: enhance reads PNG products only")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"{uri}: the PNG no longer decodes")
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def _enhanced(conf: EnhanceConfig, uri: str) -> np.ndarray | QuarantineEntry:
    """The product at `uri` read, decoded and enhanced, or why it cannot be."""
    try:
        image = _grey(read_uri(uri), uri)
    except ValueError as err:
        return QuarantineEntry(uri, STAGE, "unsupported_image", str(err))
    return clahe(image, conf.clip_limit, (conf.tiles_x, conf.tiles_y))


def key(conf: EnhanceConfig, inputs: Inputs, store: ArtifactStore) -> str:
    """The enhanced artifact's key: the CLAHE parameters and the pairs."""
    return artifact_key(STAGE, STAGE_VERSION, conf.key_params(), [inputs["pairs"].key])


def _result(enhanced: ArtifactRef, *, reused: bool) -> StageResult:
    return StageResult({"enhanced": enhanced}, {"images_enhanced": enhanced.rows}, reused)


def _row(conf: EnhanceConfig, pair: dict, side: str, product: dict, image: np.ndarray) -> dict:
    return {
        "pair_id": pair["pair_id"],
        "side": side,
        "product_id": product["product_id"],
        "version": product["version"],
        "width": image.shape[1],
        "height": image.shape[0],
        "bit_depth": 8 * image.dtype.itemsize,
        "clip_limit": conf.clip_limit,
        "tiles_x": conf.tiles_x,
        "tiles_y": conf.tiles_y,
        "pixels": image.astype(image.dtype.newbyteorder("<"), copy=False).tobytes(),
        "mission": product["mission"],
        "instrument": product["instrument"],
        "acquisition_date": product["acquisition_date"],
    }


def run(
    conf: EnhanceConfig,
    inputs: Inputs,
    store: ArtifactStore,
    output_key: str,
    progress: Progress | None = None,
) -> StageResult:
    """Enhance the images of the pairs; returns at once if this was done before."""
    pairs = inputs["pairs"]
    params = conf.key_params()
    enhanced_key = output_key
    if store.exists(STAGE, enhanced_key):
        return _result(store.ref(STAGE, enhanced_key), reused=True)
    columns = [
        "pair_id",
        *(f"{side}_{name}" for side in SIDES for name in ("product_id", "version")),
    ]
    pair_rows = store.read_table(pairs, columns=columns).to_pylist()
    sources = _sources(store) if pair_rows else {}
    jobs = [
        (pair, side, sources[(pair[f"{side}_product_id"], pair[f"{side}_version"])])
        for pair in pair_rows
        for side in SIDES
    ]
    entries: list[QuarantineEntry] = []
    with (
        store.writer(
            STAGE,
            ENHANCED,
            stage_version=STAGE_VERSION,
            params=params,
            inputs=[pairs],
            partition_by=IMAGE_PARTITIONS,
        ) as out,
        closing(
            ordered_map(
                partial(_enhanced, conf),
                [product["source_uri"] for _, _, product in jobs],
                conf.threads,
            )
        ) as made,
    ):
        rows = []
        for done, ((pair, side, product), image) in enumerate(zip(jobs, made, strict=True), 1):
            if isinstance(image, QuarantineEntry):
                entries.append(image)
            else:
                rows.append(_row(conf, pair, side, product, image))
            if done % (2 * conf.chunk_pairs) == 0 or done == len(jobs):
                out.write(pa.Table.from_pylist(rows, schema=ENHANCED.schema))
                rows = []
                if progress:
                    progress((done + 1) // 2, len(pair_rows))
        if not pair_rows:
            out.write(pa.Table.from_pylist([], schema=ENHANCED.schema))
        if entries:
            store.put_file(
                f"quarantine/{STAGE}/{enhanced_key}.parquet", entries_to_table(entries), QUARANTINE
            )
    return _result(out.ref, reused=False)


stage = Stage(STAGE, EnhanceConfig, ("pairs",), run, key)
