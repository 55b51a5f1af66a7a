"""The enhanced images of an artifact, pair by pair, one stored chunk in memory at a time."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np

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
