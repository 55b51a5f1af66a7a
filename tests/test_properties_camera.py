"""Property-based tests of the CAHV family (issue 37): project/unproject round trips, and
format/parse round trips of model files and component lists."""

from __future__ import annotations

import numpy as np
import pytest
from camera_fixtures import distorted_models, isro_rig, pinhole, stereo_cahv
from hypothesis import given, settings
from hypothesis import strategies as st

from rovervision.camera import (
    CAHV,
    CAHVOR,
    CAHVORE,
    format_model,
    parse_component_list,
    parse_model,
)

PROPERTY = settings(max_examples=60, deadline=1000, derandomize=True)
MODELS = {"CAHV": stereo_cahv()[0], "ISRO-left": isro_rig()[0], **distorted_models()}


def _ray_distance(point, origin, direction):
    rel = point - origin
    along = rel @ direction
    return float(np.linalg.norm(rel - along * direction)), float(along)


@st.composite
def pixels_inside(draw, model):
    w, h = model.image_size
    return np.array([draw(st.floats(0.0, w - 1.0)), draw(st.floats(0.0, h - 1.0))])


@pytest.mark.parametrize("name", sorted(MODELS))
@PROPERTY
@given(data=st.data(), distance=st.floats(0.2, 200.0))
def test_unproject_of_project_is_a_ray_through_the_point(name, data, distance):
    """A point in the field of view (on the linear ray of a pixel inside the image, at any
    range) projects to a pixel whose ray passes through it, pointing at it."""
    model = MODELS[name]
    linear = CAHV(c=model.c, a=model.a, h=model.h, v=model.v, image_size=model.image_size)
    origin, direction = linear.unproject(data.draw(pixels_inside(model)))
    point = origin + distance * direction
    pixel = model.project(point)
    assert np.all(np.isfinite(pixel)), (point, pixel)
    ray_origin, ray_direction = model.unproject(pixel)
    off, along = _ray_distance(point, ray_origin, ray_direction)
    assert along > 0
    assert off < 1e-9 * max(distance, 1.0), (point, pixel, off)


@pytest.mark.parametrize("name", sorted(MODELS))
@PROPERTY
@given(data=st.data(), distance=st.floats(0.2, 200.0))
def test_project_of_unproject_is_the_pixel(name, data, distance):
    model = MODELS[name]
    pixel = data.draw(pixels_inside(model))
    origin, direction = model.unproject(pixel)
    assert np.all(np.isfinite(direction)), pixel
    again = model.project(origin + distance * direction)
    assert np.abs(again - pixel).max() < 1e-6, (pixel, again)


# --- random realistic models ---
def _rotation_angles():
    return st.tuples(st.floats(-180, 180), st.floats(-60, 60), st.floats(-10, 10))


@st.composite
def models(draw, kind=None):
    yaw, pitch, roll = draw(_rotation_angles())
    centre = draw(st.lists(st.floats(-5, 5), min_size=3, max_size=3))
    f = (draw(st.floats(300, 3000)), draw(st.floats(300, 3000)))
    size = (draw(st.integers(64, 2048)), draw(st.integers(64, 2048)))
    pp = (draw(st.floats(0.3, 0.7)) * size[0], draw(st.floats(0.3, 0.7)) * size[1])
    base = pinhole(centre, yaw, pitch, roll, f=f, pp=pp, skew=draw(st.floats(-2, 2)))
    base = CAHV(c=base.c, a=base.a, h=base.h, v=base.v, image_size=size)
    kind = kind or draw(st.sampled_from(["CAHV", "CAHVOR", "CAHVORE"]))
    if kind == "CAHV":
        return base
    tilt = np.array(draw(st.lists(st.floats(-0.01, 0.01), min_size=3, max_size=3)))
    o = base.unit_axis + tilt
    r = draw(st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3))
    if kind == "CAHVOR":
        return CAHVOR(c=base.c, a=base.a, h=base.h, v=base.v, o=o, r=r, image_size=size)
    model_type = draw(st.sampled_from([1, 2, 3]))
    fixed = {1: 1.0, 2: 0.0}
    linearity = fixed[model_type] if model_type in fixed else draw(st.floats(-1.0, 1.0))
    e = draw(st.lists(st.floats(-0.01, 0.01), min_size=3, max_size=3))
    return CAHVORE(
        c=base.c, a=base.a, h=base.h, v=base.v, o=o, r=r, e=e,
        model_type=model_type, linearity=linearity, image_size=size,
    )  # fmt: skip


def _assert_same(parsed, model, rtol=0.0):
    assert type(parsed) is type(model)
    assert parsed.image_size == model.image_size
    for name in ("c", "a", "h", "v", "o", "r", "e"):
        if hasattr(model, name):
            np.testing.assert_allclose(getattr(parsed, name), getattr(model, name), rtol=rtol)
    if isinstance(model, CAHVORE):
        assert (parsed.model_type, parsed.linearity) == (model.model_type, model.linearity)


@PROPERTY
@given(model=models(), units=st.sampled_from(["m", "mm"]), derived=st.booleans())
def test_format_then_parse_gives_the_model(model, units, derived):
    text = format_model(model, units=units, derived=derived)
    # metres round-trip bit for bit; millimetres go through one multiplication and division
    _assert_same(parse_model(text, units=units), model, rtol=0.0 if units == "m" else 1e-15)


def _component_list(model, units):
    scale = 1000.0 if units == "mm" else 1.0
    parts = []
    for name in ("c", "a", "h", "v", "o", "r", "e"):
        if hasattr(model, name):
            vec = getattr(model, name) * (scale if name in "ce" else 1.0)
            parts.append("(" + ",".join(repr(x) for x in vec.tolist()) + ")")
    if isinstance(model, CAHVORE):
        parts += [str(model.model_type), repr(model.linearity)]
    return ";".join(parts)


@PROPERTY
@given(model=models(), units=st.sampled_from(["m", "mm"]), spaces=st.booleans())
def test_component_list_round_trip(model, units, spaces):
    text = _component_list(model, units)
    if spaces:
        text = text.replace(";", " ; ").replace(",", ", ")
    parsed = parse_component_list(text, units=units, image_size=model.image_size)
    _assert_same(parsed, model, rtol=0.0 if units == "m" else 1e-15)


@PROPERTY
@given(model=models())
def test_random_models_round_trip_their_pixels(model):
    """project(unproject(px)) == px for random realistic models, at their image centre."""
    w, h = model.image_size
    pixel = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    origin, direction = model.unproject(pixel)
    if not np.all(np.isfinite(direction)):
        pytest.skip("unreachable")  # pragma: no cover
    again = model.project(origin + 10.0 * direction)
    assert np.abs(again - pixel).max() < 1e-6, (pixel, again)
