"""`rover-vision camera`: inspect camera model files and stereo rigs."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NamedTuple

import typer

from roverpipeline.cli.common import Column, JsonFlag, Output, fail, rows_table

if TYPE_CHECKING:  # numpy and the camera models load when a command runs, not for `--help`
    import numpy as np

    from rovervision.camera import CameraModel

app = typer.Typer(
    help="Inspect CAHV/CAHVOR/CAHVORE camera models and stereo rigs.", no_args_is_help=True
)

UnitsOption = Annotated[
    str,
    typer.Option("--units", help="Length unit of C and E in the files: m or mm (ISRO NavCam: mm)."),
]


class Quantity(NamedTuple):
    """A row of a camera's table: its label and text for a person, its key and value for the
    JSON. A row without a label is in the JSON only (another row's text says it), one without
    a key in the table only (the JSON holds it under a key of its own)."""

    label: str | None
    text: str
    key: str | None = None
    value: Any = None


# a table of quantities has no header: a label and its text
QUANTITY_COLUMNS = (
    Column("quantity", lambda row: row.label),
    Column("value", lambda row: row.text),
)


def _load(path: Path, units: str) -> CameraModel:
    from rovervision.camera import CameraModelError, read_model

    try:
        return read_model(path, units=units)  # type: ignore[arg-type]
    except (CameraModelError, ValueError) as err:
        fail(str(err))  # one line, unwrapped, whatever the path's length


def _vector(vec: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in vec) + ")"


def _kind_rows(model: CameraModel) -> list[Quantity]:
    from rovervision.camera import CAHVORE

    kind = type(model).__name__
    if not isinstance(model, CAHVORE):
        return [Quantity("model", kind, "model", kind)]
    text = f"{kind} type {model.model_type}, linearity {model.linearity:g}"
    return [
        Quantity("model", text, "model", kind),
        Quantity(None, text, "model_type", model.model_type),
        Quantity(None, text, "linearity", model.linearity),
    ]


def _size_rows(model: CameraModel) -> list[Quantity]:
    if model.image_size is None:
        return []
    width, height = model.image_size
    fov = [
        math.degrees(2 * math.atan(width / 2 / model.hs)),
        math.degrees(2 * math.atan(height / 2 / model.vs)),
    ]
    return [
        Quantity("image size", f"{width} x {height}", "image_size_px", [width, height]),
        Quantity(
            "field of view",
            f"{fov[0]:.2f} x {fov[1]:.2f} deg (linear part)",
            "field_of_view_deg",
            fov,
        ),
    ]


def _model_rows(model: CameraModel) -> list[Quantity]:
    import numpy as np

    norm = float(np.linalg.norm(model.a))
    theta = math.degrees(model.theta)
    return [
        *_kind_rows(model),
        *_size_rows(model),
        Quantity("C (m)", _vector(model.center), "c_m", model.center),
        Quantity("A / |A|", _vector(model.unit_axis), "a_unit", model.unit_axis),
        Quantity("|A| as written", f"{norm:.6f}", "a_norm", norm),
        Quantity(
            "hs, vs (px)", f"{model.hs:.4f}, {model.vs:.4f}", "hs_vs_px", [model.hs, model.vs]
        ),
        Quantity(
            "hc, vc (px)", f"{model.hc:.4f}, {model.vc:.4f}", "hc_vc_px", [model.hc, model.vc]
        ),
        Quantity("theta", f"{theta:.4f} deg", "theta_deg", theta),
        Quantity("H'", _vector(model.h_prime), "h_prime", model.h_prime),
        Quantity("V'", _vector(model.v_prime), "v_prime", model.v_prime),
    ]


def _print_quantities(out: Output, title: str, rows: list[Quantity]) -> None:
    """The table of `rows`, or their keys and values in the JSON document."""
    for row in rows:
        if row.key is not None:
            out.put(row.key, row.value)
    shown = [row for row in rows if row.label is not None]
    out.show(rows_table(title, QUANTITY_COLUMNS, shown, show_header=False))


@app.command("show")
def show(model_file: Path, units: UnitsOption, as_json: JsonFlag = False) -> None:
    """Print a camera model's type, size and internal quantities."""
    model = _load(model_file, units)
    out = Output(as_json)
    out.put("file", str(model_file))
    _print_quantities(out, str(model_file), _model_rows(model))
    out.done()


@app.command("rig")
def rig(left_file: Path, right_file: Path, units: UnitsOption, as_json: JsonFlag = False) -> None:
    """Print a stereo rig's baseline, its id and the range resolution it gives."""
    from rovervision.camera import StereoRig
    from rovervision.distance_metrics import stereo_limit_m

    stereo = StereoRig(_load(left_file, units), _load(right_file, units))
    steps = [
        {"range_m": distance, "cm_per_px": 100 * stereo_limit_m(stereo, distance, sigma_d_px=1.0)}
        for distance in (1.0, 5.0, 10.0, 20.0)
    ]
    rows = [
        Quantity("baseline", f"{stereo.baseline:.6f} m", "baseline_m", stereo.baseline),
        Quantity("rig id", stereo.rig_id, "rig_id", stereo.rig_id),
        *(
            Quantity(
                f"range step at {step['range_m']:g} m",
                f"{step['cm_per_px']:.2f} cm per pixel of disparity",
            )
            for step in steps
        ),
    ]
    out = Output(as_json)
    _print_quantities(out, "stereo rig", rows)
    out.put("range_steps", steps)
    out.done()
