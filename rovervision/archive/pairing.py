"""Stereo pairs from products: the right image follows the left by 30-43 s on Pragyan, and
mobility ids repeat across acquisitions, so pairs are made by camera, mobility id and time.

Mars 2020 feed products are often quadrant tiles of one frame, taken at the same times and
told apart only by their frame geometry (subframe rectangle, scale, sample type), so a left
pairs only with a right of the same frame. A part of the geometry one of the two lacks does
not tell them apart: products without any (Chandrayaan-3, PDS3, sidecars, and the products
a store recorded before it kept the geometry) pair by time alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from rovervision.archive.records import ProductError, ProductRecord

DEFAULT_WINDOW_S = 120.0


@dataclass(frozen=True)
class Pair:
    """A left product and the right one taken `delay_s` after it."""

    left: ProductRecord
    right: ProductRecord

    @property
    def delay_s(self) -> float:
        return (self.right.start_time - self.left.start_time).total_seconds()


def _key(record: ProductRecord) -> tuple:
    return (
        record.mission,
        record.instrument,
        record.processing,
        record.station,
        record.mobility_id,
    )


def _frame(record: ProductRecord) -> tuple:
    return (record.subframe_rect, record.scale_factor, record.sample_type)


def _same_frame(left: ProductRecord, right: ProductRecord) -> bool:
    """Whether two products can be the eyes of one frame: each part of the frame geometry
    that both give is the same."""
    return all(a is None or b is None or a == b for a, b in zip(_frame(left), _frame(right)))


def _frame_text(record: ProductRecord) -> str:
    """The frame geometry for a message: ' of subframe (1,1,2576,1936) at scale 2 (Full)'."""
    rect, scale, sample_type = _frame(record)
    parts = [
        f"subframe ({','.join(map(str, rect))})" if rect is not None else "",
        f"at scale {scale:g}" if scale is not None else "",
        f"({sample_type})" if sample_type is not None else "",
    ]
    text = " ".join(part for part in parts if part)
    return f" of {text}" if text else ""


def make_pairs(
    records: Sequence[ProductRecord], window_s: float = DEFAULT_WINDOW_S
) -> tuple[list[Pair], list[tuple[ProductRecord, ProductError]]]:
    """Pairs, and each unpaired product with why (orphan or ambiguous_pair).

    A left pairs with the right of its group and frame taken 0 to window_s after it; when
    several fit, they pair only if each is the other's nearest in time, and a right that two
    lefts claim equally is ambiguous for both.
    """
    groups: dict[tuple, dict[str, list[ProductRecord]]] = {}
    for record in records:
        groups.setdefault(_key(record), {"left": [], "right": []})[record.camera].append(record)
    pairs: list[Pair] = []
    unpaired: list[tuple[ProductRecord, ProductError]] = []
    for group in groups.values():
        lefts = sorted(group["left"], key=lambda r: (r.start_time, r.product_id))
        rights = sorted(group["right"], key=lambda r: (r.start_time, r.product_id))

        def fits(left: ProductRecord, right: ProductRecord) -> bool:
            delay = (right.start_time - left.start_time).total_seconds()
            return 0.0 <= delay <= window_s and _same_frame(left, right)

        def nearest(candidates: list[ProductRecord], anchor: ProductRecord) -> list[ProductRecord]:
            gaps = [abs((c.start_time - anchor.start_time).total_seconds()) for c in candidates]
            best = min(gaps)
            return [c for c, g in zip(candidates, gaps) if g == best]

        matched: set[str] = set()
        for left in lefts:
            candidates = [r for r in rights if fits(left, r)]
            if not candidates:
                continue
            best = nearest(candidates, left)
            if len(best) != 1:
                continue
            right = best[0]
            claimants = nearest([lf for lf in lefts if fits(lf, right)], right)
            if claimants == [left]:
                pairs.append(Pair(left, right))
                matched |= {left.product_id, right.product_id}
        for record in lefts + rights:
            if record.product_id in matched:
                continue
            others = rights if record.camera == "left" else lefts
            partners = [
                r
                for r in others
                if r.product_id not in matched
                and (fits(record, r) if record.camera == "left" else fits(r, record))
            ]
            side = "right" if record.camera == "left" else "left"
            if partners:
                names = ", ".join(p.product_id for p in partners)
                error = ProductError(
                    "ambiguous_pair",
                    f"{record.image_path}: {len(partners)} {side} images fit within {window_s:g} s ({names})",
                )
            else:
                error = ProductError(
                    "orphan",
                    f"{record.image_path}: no {side} image of mobility id {record.mobility_id}"
                    f"{_frame_text(record)} within {window_s:g} s",
                )
            unpaired.append((record, error))
    pairs.sort(key=lambda p: (p.left.start_time, p.left.product_id))
    return pairs, unpaired
