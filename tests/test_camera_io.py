"""Reading and writing camera model text: JPL files, VisionWorkbench files, component lists."""

from __future__ import annotations

import numpy as np
import pytest
from camera_fixtures import ISRO, distorted_models, stereo_cahv

from rovervision.camera import (
    CAHV,
    CAHVORE,
    CameraModelFileError,
    StereoRig,
    format_model,
    parse_component_list,
    parse_model,
    read_model,
    write_model,
)

MODELS = {"CAHV": stereo_cahv()[0], **distorted_models()}


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("units", ["m", "mm"])
def test_write_read_round_trip(tmp_path, name, units):
    model = MODELS[name]
    path = tmp_path / f"model.{type(model).__name__.lower()}"
    write_model(model, path, units=units)
    back = read_model(path, units=units)
    assert type(back) is type(model)
    assert back.image_size == model.image_size
    if units == "m":
        assert back == model  # every number round-trips exactly
    for field in ("c", "a", "h", "v", "o", "r", "e"):
        if hasattr(model, field):
            np.testing.assert_allclose(
                getattr(back, field), getattr(model, field), rtol=1e-14, atol=1e-15
            )
    if isinstance(model, CAHVORE):
        assert (back.model_type, back.linearity) == (model.model_type, model.linearity)


def test_written_text_has_the_jpl_header_lines():
    model = MODELS["CAHVORE3"]
    text = format_model(model, units="m")
    assert "Model = CAHVORE3,0.37 = general" in text
    assert "Dimensions = 1024 768" in text
    for key in (
        "C =",
        "A =",
        "H =",
        "V =",
        "O =",
        "R =",
        "E =",
        "Hs    =",
        "Hc    =",
        "Vs    =",
        "Vc    =",
        "Theta =",
    ):
        assert f"\n{key}" in text


def test_isro_file_reads_with_its_dimensions():
    model = read_model(ISRO / "ch3_nav_right_cahv.txt", units="mm")
    assert isinstance(model, CAHV)
    assert model.image_size == (1024, 1024)
    np.testing.assert_allclose(model.c, [-0.00640296, -0.1176711, 0.32487617])


def test_visionworkbench_cahvore_file_with_t_and_p_lines():
    text = "C = 0 0 0\nA = 0 0 1\nH = 1000 0 500\nV = 0 1000 400\nO = 0 0 1\nR = 0 -0.1 0\nE = 0 0 0\nT = 3\nP = 0.37\n"
    model = parse_model(text, units="m")
    assert isinstance(model, CAHVORE) and model.model_type == 3 and model.linearity == 0.37


def test_jpl_covariance_rows_are_skipped():
    text = format_model(MODELS["CAHVOR"], units="m").replace(
        "Hs    =", "S =\n 1 0 0 0\n 0 1 0 0\nHs    ="
    )
    assert parse_model(text, units="m") == MODELS["CAHVOR"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("Model = CAHV\nC = 0 0 0\nA = 0 0 1\nH = 1000 0 500\n", "CAHV model lacks V"),
        ("C = 0 0\nA = 0 0 1\nH = 1000 0 500\nV = 0 1000 400\n", "line 1: C needs 3 numbers"),
        ("C = 0 0 x\n", "line 1: C is not numeric"),
        ("Model = PSPH\n", "unknown model 'PSPH'"),
        ("Model = CAHVORE3,1e\n", "line 1: the model's linearity is not numeric: '1e'"),
        ("C = 0 0 0\nA = 0 0 0\nH = 1000 0 500\nV = 0 1000 400\n", "A is a zero vector"),
        (
            "Model = CAHVORE3\nC = 0 0 0\nA = 0 0 1\nH = 1000 0 500\nV = 0 1000 400\nO = 0 0 1\nR = 0 0 0\nE = 0 0 0\n",
            "type 3 model lacks its linearity",
        ),
    ],
)
def test_bad_text_names_the_source_and_the_problem(text, message):
    with pytest.raises(CameraModelFileError, match=message) as err:
        parse_model(text, units="m", source="drop/cal/left.cahv")
    assert "drop/cal/left.cahv" in str(err.value)


def test_unreadable_file_names_the_file(tmp_path):
    missing = tmp_path / "nope.cahv"
    with pytest.raises(CameraModelFileError, match="nope.cahv: cannot read"):
        read_model(missing, units="m")
    binary = tmp_path / "bin.cahv"
    binary.write_bytes(b"\xff\xfe\x00C = 1 2 3")
    with pytest.raises(CameraModelFileError, match="bin.cahv: cannot read"):
        read_model(binary, units="m")


def test_component_list():
    model = parse_component_list(
        "(0.1,0.2,0.3);(0,0,1);(1000,0,500);(0,1000,400);(0,0,1);(0,-0.1,0);(0,0,0);3;0.5",
        units="mm",
    )
    assert isinstance(model, CAHVORE) and model.linearity == 0.5
    np.testing.assert_allclose(model.c, [1e-4, 2e-4, 3e-4])
    assert isinstance(
        parse_component_list("(0,0,0);(0,0,1);(1000,0,500);(0,1000,400)", units="m"), CAHV
    )
    with pytest.raises(CameraModelFileError, match="4, 6 or 9 parts, got 3"):
        parse_component_list("(0,0,0);(0,0,1);(1,2,3)", units="m", source="meta.json")


def test_rig_id_is_stable_and_changes_with_either_model():
    left, right = stereo_cahv()
    rig = StereoRig(left, right)
    assert rig.rig_id == StereoRig(*stereo_cahv()).rig_id
    assert len(rig.rig_id) == 64
    assert rig.rig_id != StereoRig(right, left).rig_id
    assert (
        rig.rig_id != StereoRig(left, right.shifted(1.0, 0.0, image_size=right.image_size)).rig_id
    )


PRAGYAN_RIG_ID = "e1d29f42acfdf5665067695a47eb9d9b5644de4ecdafcc172bf5c1b939993639"


def test_rig_id_hashes_only_the_vectors_as_written_so_every_cpu_agrees():
    """The derived Hs/Hc/Vs/Vc/Theta differ in their last bits between CPUs: an AMD EPYC
    gave the Pragyan rig another id than the machine its distance networks were trained on."""
    left, right = (
        read_model(ISRO / f"ch3_nav_{side}_cahv.txt", units="mm") for side in ("left", "right")
    )
    text = format_model(left, units="m", header=False, derived=False)
    assert "Hs" not in text and "Theta" not in text
    assert parse_model(text, units="m") == left
    assert StereoRig(left, right).rig_id == PRAGYAN_RIG_ID


@pytest.mark.parametrize(
    "bad",
    ["Dimensions = 5.5 5", "Dimensions = nan 5", "T = inf", "T = 2.5"],
)
def test_integer_fields_must_be_integers(bad):
    text = (
        "C = 0 0 0\nA = 0 0 1\nH = 1000 0 500\nV = 0 1000 400\nO = 0 0 1\nR = 0 0 0\nE = 0 0 0\n"
        + bad
        + "\n"
    )
    with pytest.raises(CameraModelFileError, match="integer"):
        parse_model(text, units="m", source="x.cahvore")
