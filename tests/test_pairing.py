"""Stereo pairing by camera, mobility id and time: the nearest-in-time rule, the window's
edges, and what is left unpaired and why."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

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
