"""Property-based fuzzing of the label and feed readers (issue 37).

Every input either parses or is refused with the reader's own ProductError / NotAProduct (or a
CameraModelError / ValueError) whose message names a file of the drop; never another exception,
never a hang (each example has a deadline, the test a timeout). Inputs are arbitrary bytes and
mutations of the seed corpus: the real labels in tests/data/realdata/ (Mars 2020 feed records,
ISRO CAHV files), the PDS3 test labels in tests/data/archive/ and the PDS4 label in
tests/data/fuzz_seeds/ (written by synth.archive.write_drop, with its PNG).
"""

from __future__ import annotations

import json
import posixpath
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rovervision.archive import m2020, pds3, pds4_ch3, sidecar
from rovervision.archive.readers import read_product
from rovervision.archive.records import NotAProduct, ProductError, ProductRecord
from rovervision.camera import CameraModelError

DATA = Path(__file__).resolve().parent / "data"
REAL = DATA / "realdata"
ARCHIVE = DATA / "archive"
SEEDS = DATA / "fuzz_seeds"

FUZZ = settings(
    max_examples=60,
    deadline=2000,  # ms per example: a reader that loops or blows up in time fails here
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
ALLOWED = (ProductError, NotAProduct, CameraModelError, ValueError)


class MemDrop:
    """DropFiles over a dict of path -> bytes."""

    def __init__(self, files: dict[str, bytes]) -> None:
        self.files = files

    def exists(self, path: str) -> bool:
        return path in self.files

    def size(self, path: str) -> int:
        return len(self.files[path])

    def read(self, path: str) -> bytes:
        return self.files[path]


def _png(width: int, height: int, channels: int = 1, depth: int = 8) -> bytes:
    dtype = np.uint8 if depth == 8 else np.uint16
    image = np.zeros((height, width, channels) if channels > 1 else (height, width), dtype)
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _dimension(meta: dict) -> tuple[int, int]:
    text = (meta.get("extended") or {}).get("dimension") or meta["dimension"]
    width, height = (int(v) for v in text.strip("()").split(","))
    return width, height


def _m2020_seed(name: str) -> tuple[str, bytes, dict[str, bytes]]:
    data = (REAL / name).read_bytes()
    width, height = _dimension(json.loads(data))
    stem = name[: -len("-metadata.json")] if name.endswith("-metadata.json") else name[:-5]
    return f"m2020/{name}", data, {f"m2020/{stem}.png": _png(width, height, 3)}


def _pds4_seed() -> tuple[str, bytes, dict[str, bytes]]:
    xml = next(SEEDS.glob("*.xml"))
    folder = "nav/data/calibrated/20230825"
    png = xml.with_suffix(".png")
    return f"{folder}/{xml.name}", xml.read_bytes(), {f"{folder}/{png.name}": png.read_bytes()}


def _msl_seed() -> tuple[str, bytes, dict[str, bytes]]:
    image = b"\x00" * 2048 + bytes(1024 * 1024)
    return (
        "msl/NLB_451022788EDR_F0060000NCAM00100M1.LBL",
        (ARCHIVE / "msl_navcam_left_detached.lbl").read_bytes(),
        {"msl/NLB_451022788EDR_F0060000NCAM00100M1.IMG": image},
    )


def _sidecar_seed(source: Path, name: str, size: tuple[int, int]) -> tuple[str, bytes, dict]:
    stem = posixpath.splitext(name)[0]
    return f"side/{name}", source.read_bytes(), {f"side/{stem}.png": _png(*size)}


SEEDS_BY_KIND = {
    "m2020_flat_0670": _m2020_seed(
        "NLF_0670_0726421423_362ECM_N0320604NCAM08111_01_095J01-metadata.json"
    ),
    "m2020_flat_0731": _m2020_seed(
        "NRF_0731_0731848568_991ECM_N0361610NCAM12731_04_195J01-metadata.json"
    ),
    "m2020_nested": _m2020_seed("NLF_1280_0780577966_409ECM_N0600186NCAM00301_01_295J.json"),
    "pds4": _pds4_seed(),
    "pds3_msl": _msl_seed(),
    "sidecar_cahv": _sidecar_seed(
        REAL / "ch3_nav_left_cahv.txt", "ch3_nav_nrl_20230825T1040153807.cahv", (1024, 1024)
    ),
    "sidecar_cahvore": _sidecar_seed(
        ARCHIVE / "navcam_cahvore.txt", "navcam_left_20240925_232917.cahvore", (640, 480)
    ),
}


def _rig() -> tuple[dict, dict]:
    listing = {
        f"nav/calibration/{n}": (REAL / n).read_bytes()
        for n in ("ch3_nav_left_cahv.txt", "ch3_nav_right_cahv.txt")
    }
    models, problems = pds4_ch3.read_rig(MemDrop(listing), sorted(listing))
    # the seed's PNG is synth's 64x48 image: the real 1024x1024 rig, resampled to it
    return {cam: m.scaled((64 / 1024, 48 / 1024)) for cam, m in models.items()}, problems


RIG, RIG_PROBLEMS = _rig()


def _read(path: str, label: bytes, others: dict[str, bytes]) -> ProductRecord | None:
    """read_product on the drop; None where the file is refused or ignored as it should be."""
    files = MemDrop({**others, path: label})
    try:
        return read_product(path, files, RIG, RIG_PROBLEMS)
    except ALLOWED as err:
        message = str(err)
        named = [p for p in files.files if p in message or posixpath.basename(p) in message]
        assert named, f"{type(err).__name__} names no file of the drop: {message!r}"
        if isinstance(err, ValueError):  # no bare ValueError is expected: report its kind
            assert isinstance(err, CameraModelError), f"bare ValueError: {message!r}"
        return None


@pytest.mark.parametrize("kind", sorted(SEEDS_BY_KIND))
def test_every_seed_is_read(kind):
    """The corpus is of working products: each unmutated seed is read."""
    path, label, others = SEEDS_BY_KIND[kind]
    record = read_product(path, MemDrop({**others, path: label}), RIG, RIG_PROBLEMS)
    assert record.label_path == path


@st.composite
def mutated(draw, seed: bytes) -> bytes:
    """`seed` with a few byte-level edits: flips, deletions, insertions, duplications, cuts."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "delete", "insert", "duplicate", "truncate", "digit"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "flip" and data:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "delete":
            del data[at : at + draw(st.integers(1, 64))]
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "duplicate":
            data[at:at] = data[at : at + draw(st.integers(1, 64))]
        elif op == "truncate":
            del data[at:]
        elif op == "digit":  # numbers are where the readers' checks live
            digits = [i for i, b in enumerate(data) if 48 <= b <= 57]
            if digits:
                i = draw(st.sampled_from(digits))
                data[i : i + 1] = draw(st.sampled_from([b"9", b"0", b"-", b".", b"e", b"99999"]))
    return bytes(data)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", sorted(SEEDS_BY_KIND))
@FUZZ
@given(data=st.data())
def test_mutated_labels_parse_or_are_refused(kind, data):
    path, label, others = SEEDS_BY_KIND[kind]
    _read(path, data.draw(mutated(label)), others)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=8,
)


def _paths(value, prefix=()):
    if isinstance(value, dict):
        for key, item in value.items():
            yield prefix + (key,)
            yield from _paths(item, prefix + (key,))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["m2020_flat_0731", "m2020_nested"])
@FUZZ
@given(data=st.data())
def test_m2020_records_with_any_field_replaced(kind, data):
    """A real feed record with one field (at any depth) replaced by any JSON value, or dropped."""
    path, label, others = SEEDS_BY_KIND[kind]
    meta = json.loads(label)
    where = data.draw(st.sampled_from(sorted(_paths(meta), key=repr)))
    parent = meta
    for key in where[:-1]:
        parent = parent[key]
    if data.draw(st.booleans()):
        del parent[where[-1]]
    else:
        parent[where[-1]] = data.draw(JSON_VALUES)
    _read(path, json.dumps(meta).encode(), others)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    "path",
    [
        "x/a-metadata.json",
        "x/a.json",
        "x/a.LBL",
        "x/a.IMG",
        "x/a.cahv",
        "x/a.cahvore",
        "nav/data/calibrated/20230825/a.xml",
    ],
)
@FUZZ
@given(blob=st.binary(max_size=512))
def test_arbitrary_bytes_are_refused_or_ignored(path, blob):
    assert _read(path, blob, {}) is None


@FUZZ
@given(head=st.binary(max_size=256) | st.text(max_size=256).map(str.encode))
def test_accepts_and_top_level_keys_never_raise(head):
    keys = m2020.top_level_keys(head)
    assert isinstance(keys, set) and all(isinstance(k, str) for k in keys)
    for name in ("a-metadata.json", "a.json", "a.lbl", "a.img", "a.cahv", "a.xml"):
        for module in (m2020, pds3, pds4_ch3, sidecar):
            assert module.accepts(name, head) in (True, False)


@FUZZ
@given(
    record=st.dictionaries(st.text(max_size=10), JSON_VALUES, max_size=5),
    cut=st.integers(0, 4096),
)
def test_top_level_keys_of_a_json_object_head(record, cut):
    """Every key whose colon lies inside the head is found; nothing else is."""
    text = json.dumps(record)
    head = text.encode()[:cut]
    keys = m2020.top_level_keys(head)
    assert keys <= set(record)
    if cut >= len(text.encode()):
        assert keys == set(record)
