"""Stereo pairing by camera, mobility id, frame geometry and time: the nearest-in-time rule,
the window's edges, the tiles of one frame, and what is left unpaired and why."""

from __future__ import annotations

from dataclasses import replace
from datetime import datetime, timedelta, timezone

import pytest

from rovervision.archive.pairing import make_pairs
from rovervision.archive.records import ProductRecord

T0 = datetime(2023, 8, 25, 10, 0, tzinfo=timezone.utc)


def product(name: str, camera: str, seconds: float, mobility_id: int = 7) -> ProductRecord:
    return ProductRecord(
        product_id=name,
        mission="ch3",
        instrument="navcam",
        camera=camera,
        processing="calibrated",
        start_time=T0 + timedelta(seconds=seconds),
        width=1024,
        height=1024,
        bit_depth=8,
        image_path=f"data/{name}.png",
        label_path=f"data/{name}.xml",
        station="ladak",
        mobility_id=mobility_id,
    )


def names(pairs) -> list[tuple[str, str]]:
    return [(p.left.product_id, p.right.product_id) for p in pairs]


def codes(unpaired) -> dict[str, str]:
    return {record.product_id: error.code for record, error in unpaired}


def test_a_repeated_mobility_id_pairs_by_time():
    records = [
        product("l1", "left", 0),
        product("r1", "right", 35),
        product("l2", "left", 600),
        product("r2", "right", 643),
    ]
    pairs, unpaired = make_pairs(records)
    assert names(pairs) == [("l1", "r1"), ("l2", "r2")] and unpaired == []
    assert [p.delay_s for p in pairs] == [35.0, 43.0]


def test_the_window_holds_its_end_and_nothing_before_the_left():
    pairs, unpaired = make_pairs([product("l", "left", 0), product("r", "right", 120)], 120)
    assert names(pairs) == [("l", "r")]
    pairs, unpaired = make_pairs([product("l", "left", 0), product("r", "right", 120.5)], 120)
    assert pairs == [] and codes(unpaired) == {"l": "orphan", "r": "orphan"}
    pairs, unpaired = make_pairs([product("l", "left", 10), product("r", "right", 0)])
    assert pairs == [] and codes(unpaired) == {"l": "orphan", "r": "orphan"}


def test_the_nearest_right_pairs_and_the_later_one_is_an_orphan():
    records = [product("l", "left", 0), product("r1", "right", 35), product("r2", "right", 90)]
    pairs, unpaired = make_pairs(records)
    assert names(pairs) == [("l", "r1")]
    assert codes(unpaired) == {"r2": "orphan"}


def test_a_right_two_lefts_claim_equally_is_ambiguous_for_all_three():
    records = [product("la", "left", 0), product("lb", "left", 0), product("r", "right", 35)]
    pairs, unpaired = make_pairs(records)
    assert pairs == []
    assert codes(unpaired) == {
        "la": "ambiguous_pair",
        "lb": "ambiguous_pair",
        "r": "ambiguous_pair",
    }
    message = {r.product_id: e.message for r, e in unpaired}["r"]
    assert message.startswith("data/r.png: 2 left images fit within 120 s") and "la, lb" in message


def test_a_left_with_two_equally_near_rights_is_ambiguous():
    records = [product("l", "left", 0), product("ra", "right", 35), product("rb", "right", 35)]
    pairs, unpaired = make_pairs(records)
    assert pairs == []
    assert set(codes(unpaired).values()) == {"ambiguous_pair"} and len(unpaired) == 3


def test_other_mobility_ids_never_pair():
    records = [product("l", "left", 0, mobility_id=7), product("r", "right", 35, mobility_id=8)]
    pairs, unpaired = make_pairs(records)
    assert pairs == []
    message = {r.product_id: e.message for r, e in unpaired}["l"]
    assert message == "data/l.png: no right image of mobility id 7 within 120 s"


TILE_01, TILE_04 = (1, 1, 2576, 1936), (2545, 1, 2576, 1936)  # sol 1110, as the feed gives them


def m2020(
    name: str,
    camera: str,
    seconds: float,
    rect: tuple[int, int, int, int] | None = TILE_01,
    scale: float | None = 2.0,
    sample_type: str | None = "Full",
) -> ProductRecord:
    """A Mars 2020 feed product: no station or mobility id, its frame geometry as given."""
    return ProductRecord(
        product_id=name,
        mission="m2020",
        instrument="navcam",
        camera=camera,
        processing="raw",
        start_time=T0 + timedelta(seconds=seconds),
        width=1288,
        height=968,
        bit_depth=8,
        image_path=f"{name}.png",
        label_path=f"{name}.json",
        subframe_rect=rect,
        scale_factor=scale,
        sample_type=sample_type,
    )


def test_the_tiles_of_one_frame_pair_tile_with_tile():
    records = [
        m2020("l04", "left", 0, TILE_04),
        m2020("r01", "right", 0.036, TILE_01),
        m2020("l01", "left", 0, TILE_01),
        m2020("r04", "right", 0.036, TILE_04),
    ]
    pairs, unpaired = make_pairs(records)
    assert names(pairs) == [("l01", "r01"), ("l04", "r04")] and unpaired == []
    # without their geometry the same four are what pairing saw before: all ambiguous
    bare = [replace(r, subframe_rect=None, scale_factor=None, sample_type=None) for r in records]
    pairs, unpaired = make_pairs(bare)
    assert pairs == [] and set(codes(unpaired).values()) == {"ambiguous_pair"}
    assert len(unpaired) == 4


@pytest.mark.parametrize(
    ("full", "other"),
    [
        ({"sample_type": "Full"}, {"sample_type": "Thumbnail"}),
        # a full-resolution window and the whole frame binned 4x, taken together
        (
            {"rect": (1913, 1433, 1296, 976), "scale": 1.0},
            {"rect": (1, 1, 5120, 3840), "scale": 4.0},
        ),
    ],
    ids=["thumbnail", "window"],
)
def test_products_of_one_time_pair_with_their_own_kind(full, other):
    records = [
        m2020("lf", "left", 0, **full),
        m2020("lo", "left", 0, **other),
        m2020("ro", "right", 0, **other),
        m2020("rf", "right", 0, **full),
    ]
    pairs, unpaired = make_pairs(records)
    assert sorted(names(pairs)) == [("lf", "rf"), ("lo", "ro")] and unpaired == []


def test_a_tile_whose_partner_is_missing_is_an_orphan_of_its_frame():
    records = [
        m2020("l01", "left", 0, TILE_01),
        m2020("l04", "left", 0, TILE_04),
        m2020("r01", "right", 0.036, TILE_01),
    ]
    pairs, unpaired = make_pairs(records)
    assert names(pairs) == [("l01", "r01")] and codes(unpaired) == {"l04": "orphan"}
    (error,) = [e for _, e in unpaired]
    assert error.message == (
        "l04.png: no right image of mobility id None of subframe (2545,1,2576,1936) "
        "at scale 2 (Full) within 120 s"
    )


def test_geometry_one_product_lacks_does_not_tell_frames_apart():
    """A product a store recorded before it kept the geometry, or a record without a sample
    type, pairs by time with one that has them."""
    for right in (
        m2020("r", "right", 0.036, rect=None, scale=None, sample_type=None),
        m2020("r", "right", 0.036, sample_type=None),
    ):
        pairs, unpaired = make_pairs([m2020("l", "left", 0), right])
        assert names(pairs) == [("l", "r")] and unpaired == []
