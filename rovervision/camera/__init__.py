"""JPL CAHV-family camera models, stereo triangulation and epipolar rectification."""

from rovervision.camera.checks import image_size_mismatch
from rovervision.camera.io import (
    CameraModelFileError,
    format_model,
    parse_component_list,
    parse_model,
    read_model,
    write_model,
)
from rovervision.camera.linearize import (
    EpipolarPair,
    LinearizedCamera,
    linearize_model,
    linearize_pair,
)
from rovervision.camera.models import CAHV, CAHVOR, CAHVORE, CameraModel, CameraModelError
from rovervision.camera.rig import StereoRig
from rovervision.camera.triangulate import triangulate, triangulate_rays

__all__ = [
    "CAHV",
    "CAHVOR",
    "CAHVORE",
    "CameraModel",
    "CameraModelError",
    "CameraModelFileError",
    "EpipolarPair",
    "LinearizedCamera",
    "StereoRig",
    "format_model",
    "image_size_mismatch",
    "linearize_model",
    "linearize_pair",
    "parse_component_list",
    "parse_model",
    "read_model",
    "triangulate",
    "triangulate_rays",
    "write_model",
]
