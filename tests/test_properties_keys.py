"""Property-based tests of artifact keys (issue 37): schemas.keys.artifact_key and canonical_json."""

from __future__ import annotations

import datetime
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from roverpipeline.schemas.keys import KEY_LENGTH, artifact_key, canonical_json

PROPERTY = settings(max_examples=80, deadline=500, derandomize=True)
LEAVES = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=10)
)
JSON = st.recursive(
    LEAVES,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=12,
)
PARAMS = st.dictionaries(st.text(max_size=8), JSON, max_size=6)
INPUTS = st.lists(st.text(alphabet="0123456789abcdef", min_size=32, max_size=32), max_size=3)


def _reordered(value, order):
    """The same value with every dict's items inserted in another order."""
    if isinstance(value, dict):
        items = [(k, _reordered(v, order)) for k, v in value.items()]
        return dict(order(items))
    if isinstance(value, list):
        return [_reordered(v, order) for v in value]
    return value


@PROPERTY
@given(params=PARAMS, inputs=INPUTS, seed=st.randoms(use_true_random=False))
def test_key_is_independent_of_insertion_order(params, inputs, seed):
    def shuffled(items):
        items = list(items)
        seed.shuffle(items)
        return items

    key = artifact_key("stage", 1, params, inputs)
    assert key == artifact_key("stage", 1, _reordered(params, shuffled), inputs)
    assert key == artifact_key("stage", 1, _reordered(params, reversed), inputs)
    assert len(key) == KEY_LENGTH and int(key, 16) >= 0
    assert canonical_json(params) == canonical_json(_reordered(params, shuffled))
    assert json.loads(canonical_json(params)) == params


@PROPERTY
@given(params=PARAMS.filter(bool), data=st.data())
def test_key_changes_when_any_param_value_changes(params, data):
    name = data.draw(st.sampled_from(sorted(params)))
    new = data.draw(JSON.filter(lambda v: canonical_json(v) != canonical_json(params[name])))
    key = artifact_key("stage", 1, params, [])
    assert key != artifact_key("stage", 1, {**params, name: new}, [])


@PROPERTY
@given(params=PARAMS, inputs=INPUTS, version=st.integers(0, 10**6))
def test_key_changes_with_stage_version_and_inputs(params, inputs, version):
    key = artifact_key("stage", version, params, inputs)
    assert key != artifact_key("stage", version + 1, params, inputs)
    assert key != artifact_key("other", version, params, inputs)
    assert key != artifact_key("stage", version, params, [*inputs, "f" * 32])


def _inside(draw, bad):
    """`bad` placed somewhere inside a JSON value, and the path canonical_json should name."""
    value, where = bad, ""
    for _ in range(draw(st.integers(0, 3))):
        if draw(st.booleans()):
            key = draw(st.text(alphabet="abc", min_size=1, max_size=3))
            value, where = {key: value}, f"[{key!r}]" + where
        else:
            value, where = [value], "[0]" + where
    return value, where


NOT_JSON = st.sampled_from(
    [
        float("nan"),
        float("inf"),
        -float("inf"),
        np.float32(1.5),
        np.int64(3),
        np.bool_(True),
        np.array([1.0]),
        datetime.date(2024, 9, 25),
        b"bytes",
        {1, 2},
        object(),
        {1: "int key"},
        {("a",): "tuple key"},
        complex(1, 2),
    ]
)


@PROPERTY
@given(bad=NOT_JSON, data=st.data())
def test_canonical_json_refuses_non_json_naming_the_place(bad, data):
    value, where = _inside(data.draw, bad)
    with pytest.raises(TypeError) as info:
        canonical_json(value, "params")
    assert str(info.value).startswith("params" + where), (str(info.value), where)
    with pytest.raises(TypeError):
        artifact_key("stage", 1, {"p": value}, [])


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_a_numpy_float64_keys_as_the_float_it_is(value):
    """numpy.float64 subclasses float and is written as that float; other numpy scalars,
    which are not floats or ints, are refused."""
    assert canonical_json({"x": np.float64(value)}) == canonical_json({"x": value})
    key = artifact_key("stage", 1, {"x": value}, [])
    assert artifact_key("stage", 1, {"x": np.float64(value)}, []) == key
    with pytest.raises(TypeError, match="numpy"):
        canonical_json({"x": np.float32(value)})


def test_canonical_json_refuses_a_circular_value_with_type_error():
    loop: list = []
    loop.append(loop)
    with pytest.raises(TypeError, match="contains itself"):
        canonical_json(loop)
