"""`rover-vision camera`: inspect camera model files and stereo rigs."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from cli.common import console, fail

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


def _load(path: Path, units: str) -> CameraModel:
    from rovervision.camera import CameraModelError, read_model

    try:
        return read_model(path, units=units)  # type: ignore[arg-type]
    except (CameraModelError, ValueError) as err:
        fail(str(err))  # one line, unwrapped, whatever the path's length


def _vector(vec: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.6g}" for x in vec) + ")"


def _model_rows(model: CameraModel) -> list[tuple[str, str]]:
    import numpy as np

    from rovervision.camera import CAHVORE

    kind = type(model).__name__
    if isinstance(model, CAHVORE):
        kind += f" type {model.model_type}, linearity {model.linearity:g}"
    rows = [("model", kind)]
    if model.image_size is not None:
        width, height = model.image_size
        rows.append(("image size", f"{width} x {height}"))
        rows.append(
            (
                "field of view",
                (
                    f"{math.degrees(2 * math.atan(width / 2 / model.hs)):.2f} x "
                    f"{math.degrees(2 * math.atan(height / 2 / model.vs)):.2f} deg (linear part)"
                ),
            )
        )
    rows += [
        ("C (m)", _vector(model.center)),
        ("A / |A|", _vector(model.unit_axis)),
        ("|A| as written", f"{np.linalg.norm(model.a):.6f}"),
        ("hs, vs (px)", f"{model.hs:.4f}, {model.vs:.4f}"),
        ("hc, vc (px)", f"{model.hc:.4f}, {model.vc:.4f}"),
        ("theta", f"{math.degrees(model.theta):.4f} deg"),
        ("H'", _vector(model.h_prime)),
        ("V'", _vector(model.v_prime)),
    ]
    return rows


@app.command("show")
def show(model_file: Path, units: UnitsOption) -> None:
    """Print a camera model's type, size and internal quantities."""
    model = _load(model_file, units)
    table = Table(title=str(model_file), show_header=False)
    for name, value in _model_rows(model):
        table.add_row(name, value)
    console.print(table)


@app.command("rig")
def rig(left_file: Path, right_file: Path, units: UnitsOption) -> None:
    """Print a stereo rig's baseline, its id and the range resolution it gives."""
    from rovervision.camera import StereoRig
    from rovervision.distance_metrics import stereo_limit_m

    left, right = _load(left_file, units), _load(right_file, units)
    stereo = StereoRig(left, right)
    table = Table(title="stereo rig", show_header=False)
    table.add_row("baseline", f"{stereo.baseline:.6f} m")
    table.add_row("rig id", stereo.rig_id)
    for distance in (1.0, 5.0, 10.0, 20.0):
        per_pixel = stereo_limit_m(stereo, distance, sigma_d_px=1.0)
        table.add_row(
            f"range step at {distance:g} m", f"{100 * per_pixel:.2f} cm per pixel of disparity"
        )
    console.print(table)
