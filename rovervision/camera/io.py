"""Camera model files: the JPL text format (.cahv, .cahvor, .cahvore) and component lists.

Units are always explicit: files state lengths (C, E) in their own unit, which the
caller names ("m" or "mm"); every model in memory is in metres.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Literal

import numpy as np

from rovervision import __version__
from rovervision.camera.models import CAHV, CAHVOR, CAHVORE, CameraModel, CameraModelError

Units = Literal["m", "mm"]
_METRES_PER_UNIT = {"m": 1.0, "mm": 1e-3}
_LINE = re.compile(r"^\s*([A-Za-z][A-Za-z ]*?)\s*=\s*(.*?)\s*$")
_MODEL_NAME = re.compile(r"^(CAHVORE|CAHVOR|CAHV)([123])?(?:\s*,\s*([-+0-9.eE]+))?", re.IGNORECASE)
_VECTOR_KEYS = ("C", "A", "H", "V", "O", "R", "E")
_DESCRIPTIONS = {
    "CAHV": "perspective, linear",
    "CAHVOR": "perspective, distortion",
    "CAHVORE1": "perspective, distortion, pupil",
    "CAHVORE2": "fish-eye",
    "CAHVORE3": "general",
}


class CameraModelFileError(CameraModelError):
    """A camera model file or text that cannot be read; the message names the source."""


def _metres_per_unit(units: str) -> float:
    if units not in _METRES_PER_UNIT:
        raise ValueError(f"units must be one of {sorted(_METRES_PER_UNIT)}, got {units!r}")
    return _METRES_PER_UNIT[units]


def _numbers(text: str, count: int, key: str, where: str) -> list[float]:
    parts = text.replace("(", " ").replace(")", " ").replace(",", " ").split()
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise CameraModelFileError(f"{where}: {key} is not numeric: {text!r}") from None
    if len(values) != count:
        raise CameraModelFileError(f"{where}: {key} needs {count} numbers, got {len(values)}")
    return values


def _integers(text: str, count: int, key: str, where: str) -> list[int]:
    values = _numbers(text, count, key, where)
    if not all(math.isfinite(v) and v == int(v) for v in values):
        raise CameraModelFileError(f"{where}: {key} needs {count} integer(s), got {text!r}")
    return [int(v) for v in values]


def _build(
    kind: str,
    vectors: dict[str, list[float]],
    model_type: int | None,
    linearity: float | None,
    image_size: tuple[int, int] | None,
    scale: float,
    where: str,
) -> CameraModel:
    needed = {"CAHV": _VECTOR_KEYS[:4], "CAHVOR": _VECTOR_KEYS[:6], "CAHVORE": _VECTOR_KEYS}[kind]
    missing = [k for k in needed if k not in vectors]
    if missing:
        raise CameraModelFileError(f"{where}: {kind} model lacks {', '.join(missing)}")
    args = {k.lower(): np.array(vectors[k]) for k in needed}
    args["c"] = args["c"] * scale
    try:
        if kind == "CAHV":
            return CAHV(**args, image_size=image_size)
        if kind == "CAHVOR":
            return CAHVOR(**args, image_size=image_size)
        if model_type is None:
            raise CameraModelFileError(f"{where}: CAHVORE model lacks its type (1, 2 or 3)")
        if linearity is None:
            linearity = {1: 1.0, 2: 0.0}.get(model_type)
            if linearity is None:
                raise CameraModelFileError(f"{where}: CAHVORE type 3 model lacks its linearity")
        args["e"] = args["e"] * scale
        return CAHVORE(**args, model_type=model_type, linearity=linearity, image_size=image_size)
    except CameraModelFileError:
        raise
    except CameraModelError as err:
        raise CameraModelFileError(f"{where}: {err}") from None


def parse_model(text: str, *, units: Units, source: str = "<text>") -> CameraModel:
    """A camera model from JPL text ("Model =", "Dimensions =", "C =" ... lines)."""
    scale = _metres_per_unit(units)
    kind: str | None = None
    model_type: int | None = None
    linearity: float | None = None
    image_size: tuple[int, int] | None = None
    vectors: dict[str, list[float]] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        where = f"{source}: line {number}"
        match = _LINE.match(line.split("#", 1)[0])
        if match is None:
            continue  # comments, blank lines and the rows of covariance matrices
        key, value = match.group(1).strip(), match.group(2)
        if key == "Model":
            name = _MODEL_NAME.match(value)
            if name is None:
                raise CameraModelFileError(f"{where}: unknown model {value!r}")
            kind = name.group(1).upper()
            model_type = int(name.group(2)) if name.group(2) else model_type
            if name.group(3):
                linearity = _numbers(name.group(3), 1, "the model's linearity", where)[0]
        elif key == "Dimensions":
            width, height = _integers(value, 2, key, where)
            image_size = (width, height)
        elif key in _VECTOR_KEYS:
            vectors[key] = _numbers(value, 3, key, where)
        elif key == "T":
            model_type = _integers(value, 1, key, where)[0]
        elif key == "P":
            linearity = _numbers(value, 1, key, where)[0]
    if kind is None:
        kind = "CAHVORE" if "E" in vectors else "CAHVOR" if "O" in vectors else "CAHV"
    if kind == "CAHVORE" and model_type is None and linearity is None:
        model_type = 1
    return _build(kind, vectors, model_type, linearity, image_size, scale, source)


def read_model(path: str | Path, *, units: Units) -> CameraModel:
    """Read a .cahv/.cahvor/.cahvore (or ISRO .txt) camera model file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii", errors="strict")
    except (OSError, UnicodeDecodeError) as err:
        raise CameraModelFileError(f"{path}: cannot read camera model: {err}") from None
    return parse_model(text, units=units, source=str(path))


def parse_component_list(
    text: str, *, units: Units, image_size: tuple[int, int] | None = None, source: str = "<text>"
) -> CameraModel:
    """A model from a "(C);(A);(H);(V)[;(O);(R)[;(E);T;P]]" list, as raw-image metadata gives."""
    scale = _metres_per_unit(units)
    parts = [p.strip() for p in text.split(";")]
    kinds = {4: "CAHV", 6: "CAHVOR", 9: "CAHVORE"}
    if len(parts) not in kinds:
        raise CameraModelFileError(
            f"{source}: a component list has 4, 6 or 9 parts, got {len(parts)}"
        )
    vectors = {k: _numbers(p, 3, k, source) for k, p in zip(_VECTOR_KEYS, parts[:7])}
    model_type = linearity = None
    if len(parts) == 9:
        model_type = _integers(parts[7], 1, "T", source)[0]
        linearity = _numbers(parts[8], 1, "P", source)[0]
    return _build(kinds[len(parts)], vectors, model_type, linearity, image_size, scale, source)


def _model_line(model: CameraModel) -> str:
    if isinstance(model, CAHVORE):
        name = f"CAHVORE{model.model_type}"
        suffix = f",{model.linearity!r}" if model.model_type == 3 else ""
        return f"Model = {name}{suffix} = {_DESCRIPTIONS[name]}"
    name = type(model).__name__
    return f"Model = {name} = {_DESCRIPTIONS[name]}"


def format_model(
    model: CameraModel, *, units: Units, header: bool = True, derived: bool = True
) -> str:
    """JPL text of a model, lengths written in `units`, every number round-tripping exactly.

    derived=False leaves out Hs, Hc, Vs, Vc and Theta: computed from the vectors, their last
    bits follow the CPU's float kernels, so text that identifies a model must not hold them.
    """
    scale = 1.0 / _metres_per_unit(units)
    lines = [f"# rover-vision {__version__}, lengths in {units}"] if header else []
    lines.append(_model_line(model))
    if model.image_size is not None:
        lines.append(f"Dimensions = {model.image_size[0]} {model.image_size[1]}")
    for key in _VECTOR_KEYS:
        vec = getattr(model, key.lower(), None)
        if vec is None:
            continue
        if key in ("C", "E"):
            vec = vec * scale
        lines.append(f"{key} = " + " ".join(f"{x!r}" for x in vec.tolist()))
    if not derived:
        return "\n".join(lines) + "\n"
    lines += [
        f"Hs    = {model.hs!r}",
        f"Hc    = {model.hc!r}",
        f"Vs    = {model.vs!r}",
        f"Vc    = {model.vc!r}",
        f"Theta = {model.theta!r} ({math.degrees(model.theta):.6f} deg)",
    ]
    return "\n".join(lines) + "\n"


def write_model(model: CameraModel, path: str | Path, *, units: Units) -> None:
    """Write a model in JPL text format."""
    Path(path).write_text(format_model(model, units=units), encoding="ascii")
