"""What several stages read from their inputs: the enhanced images pair by pair (one stored
chunk in memory at a time), each pair's rig, and the detections per image."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import pyarrow as pa

from rovervision.camera import StereoRig, parse_model
from rovervision.detect import Detection
from schemas import ArtifactRef
from storage import ArtifactStore

# what grouping rows into pairs and decode_image take from an enhanced row
IMAGE_COLUMNS = ("pair_id", "side", "product_id", "width", "height", "bit_depth", "pixels")
_SAMPLES = {8: np.dtype(np.uint8), 16: np.dtype("<u2")}  # the stored samples, by bit depth


def _binary_views(column: pa.ChunkedArray) -> list[np.ndarray | None]:
    """Each value of a binary column as a uint8 view of the column's own buffer (no copy)."""
    views: list[np.ndarray | None] = []
    for chunk in column.chunks:
        _, offsets, data = chunk.buffers()
        bounds = np.frombuffer(offsets, np.int32)[chunk.offset : chunk.offset + len(chunk) + 1]
        flat = np.frombuffer(data, np.uint8) if data is not None else np.zeros(0, np.uint8)
        flat.flags.writeable = False  # the table's memory, which others may be reading
        valid = chunk.is_valid().to_numpy(zero_copy_only=False)
        views += [
            flat[start:end] if ok else None
            for start, end, ok in zip(bounds[:-1].tolist(), bounds[1:].tolist(), valid)
        ]
    return views


def _rows(table: pa.Table) -> list[dict]:
    """The rows of an enhanced chunk as dicts; `pixels` as views, the rest as Python values."""
    names = [name for name in table.column_names if name != "pixels"]
    values = [table.column(name).to_pylist() for name in names]
    rows = [dict(zip(names, row)) for row in zip(*values)] if names else []
    if "pixels" in table.column_names:
        if not rows:
            rows = [{} for _ in range(table.num_rows)]
        for row, pixels in zip(rows, _binary_views(table.column("pixels")), strict=True):
            row["pixels"] = pixels
    return rows


def pairs_of(
    store: ArtifactStore, enhanced: ArtifactRef, columns: Sequence[str] | None = None
) -> Iterator[list[dict]]:
    """The enhanced rows grouped by pair (left first), as soon as both sides are read; a
    pair with one image left (the other was quarantined) comes at the end, alone.

    Each stored chunk is read once, with `columns` (all by default) and those decode_image
    needs; a row's `pixels` is a read-only view of the chunk read, not a copy."""
    wanted = None if columns is None else list(dict.fromkeys([*IMAGE_COLUMNS, *columns]))
    pending: dict[str, list[dict]] = {}
    sides: dict[str, set[str]] = {}
    # only which pair has which sides, so the files are not checked here: each is checked
    # (sha256) below, as it is read for its rows
    listed = store.read_table(enhanced, columns=["pair_id", "side"], verify=False)
    for pair_id, side in zip(
        listed.column("pair_id").to_pylist(), listed.column("side").to_pylist()
    ):
        sides.setdefault(pair_id, set()).add(side)
    for table in store.iter_tables(enhanced, columns=wanted):
        for row in _rows(table):
            group = pending.setdefault(row["pair_id"], [])
            group.append(row)
            if len(group) == len(sides[row["pair_id"]]):
                yield sorted(pending.pop(row["pair_id"]), key=lambda r: r["side"])


def decode_image(row: dict) -> np.ndarray:
    """The pixels of an enhanced row: a (height, width) uint8 or uint16 array of its own."""
    samples = _SAMPLES.get(row["bit_depth"])
    if samples is None:
        raise ValueError(
            f"enhanced image of {row['product_id']}: bit depth {row['bit_depth']} is not 8 or 16"
        )
    pixels = np.frombuffer(row["pixels"], samples) if row["pixels"] is not None else None
    if pixels is None or pixels.size != row["width"] * row["height"]:
        raise ValueError(
            f"enhanced image of {row['product_id']} does not hold "
            f"{row['width']}x{row['height']} samples"
        )
    return pixels.reshape(row["height"], row["width"]).astype(samples.newbyteorder("="))


def pair_rigs(store: ArtifactStore, pairs: ArtifactRef) -> dict[str, StereoRig | None]:
    """pair_id -> its rig from the models ingest recorded (None where it had none); pairs
    whose models read the same share one rig, parsed once."""
    rigs: dict[str, StereoRig | None] = {}
    parsed: dict[tuple[str, str], StereoRig] = {}
    columns = ["pair_id", "left_model", "right_model"]
    for row in store.read_table(pairs, columns=columns).to_pylist():
        texts = (row["left_model"], row["right_model"])
        if not all(texts):
            rigs[row["pair_id"]] = None
            continue
        if texts not in parsed:
            left = parse_model(texts[0], units="m", source=f"{row['pair_id']} left")
            right = parse_model(texts[1], units="m", source=f"{row['pair_id']} right")
            parsed[texts] = StereoRig(left, right)
        rigs[row["pair_id"]] = parsed[texts]
    return rigs


def rig_ids(store: ArtifactStore, pairs: ArtifactRef) -> dict[str, str | None]:
    """pair_id -> the id of its rig (None where its products carried no models)."""
    columns = ["pair_id", "rig_id"]
    return {r["pair_id"]: r["rig_id"] for r in store.read_table(pairs, columns=columns).to_pylist()}


def detections_by_image(rows: list[dict]) -> dict[tuple[str, str], list[Detection]]:
    """(pair_id, side) -> its detections in `detection` order, from a detections table."""
    grouped: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        grouped.setdefault((row["pair_id"], row["side"]), []).append(row)
    return {
        key: [
            Detection(r["class"], r["score"], r["x0"], r["y0"], r["x1"], r["y1"])
            for r in sorted(rows, key=lambda r: r["detection"])
        ]
        for key, rows in grouped.items()
    }


def left_images(store: ArtifactStore, enhanced: ArtifactRef, pair_ids: set[str]) -> dict:
    """pair_id -> its enhanced left image, for the pairs asked."""
    images = {}
    for table in store.iter_tables(enhanced, columns=list(IMAGE_COLUMNS)):
        for row in _rows(table):  # pixels as views: only the images asked for are copied
            if row["side"] == "left" and row["pair_id"] in pair_ids:
                images[row["pair_id"]] = decode_image(row)
    return images
