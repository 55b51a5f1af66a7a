"""What several stages read from their inputs: the enhanced images pair by pair (one stored
chunk in memory at a time), each pair's rig, and the detections per image."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

from rovervision.camera import StereoRig, parse_model
from rovervision.detect import Detection
from schemas import ArtifactRef
from storage import ArtifactStore


def pairs_of(store: ArtifactStore, enhanced: ArtifactRef) -> Iterator[list[dict]]:
    """The enhanced rows grouped by pair (left first), as soon as both sides are read; a
    pair with one image left (the other was quarantined) comes at the end, alone."""
    pending: dict[str, list[dict]] = {}
    sides: dict[str, set[str]] = {}
    for row in store.read_table(enhanced, columns=["pair_id", "side"]).to_pylist():
        sides.setdefault(row["pair_id"], set()).add(row["side"])
    for table in store.iter_tables(enhanced):
        for row in table.to_pylist():
            group = pending.setdefault(row["pair_id"], [])
            group.append(row)
            if len(group) == len(sides[row["pair_id"]]):
                yield sorted(pending.pop(row["pair_id"]), key=lambda r: r["side"])


def decode_image(row: dict) -> np.ndarray:
    """The pixels of an enhanced row."""
    image = cv2.imdecode(np.frombuffer(row["png"], np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"enhanced image of {row['product_id']} does not decode")
    return image


def pair_rigs(store: ArtifactStore, pairs: ArtifactRef) -> dict[str, StereoRig | None]:
    """pair_id -> its rig from the models ingest recorded (None where it had none)."""
    rigs = {}
    columns = ["pair_id", "left_model", "right_model"]
    for row in store.read_table(pairs, columns=columns).to_pylist():
        if row["left_model"] and row["right_model"]:
            left = parse_model(row["left_model"], units="m", source=f"{row['pair_id']} left")
            right = parse_model(row["right_model"], units="m", source=f"{row['pair_id']} right")
            rigs[row["pair_id"]] = StereoRig(left, right)
        else:
            rigs[row["pair_id"]] = None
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
