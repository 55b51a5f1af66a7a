"""`rover-vision perceive`: the onboard path on one stereo pair, printed as the objects table."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import cv2
import typer
from rich.console import Console
from rich.table import Table

console = Console()


def _image(path: Path):
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        console.print(f"[red]error:[/red] {path}: not a readable image")
        raise typer.Exit(2)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image


def perceive(
    left: Annotated[Path, typer.Argument(help="Left NavCam image (PNG).")],
    right: Annotated[Path, typer.Argument(help="Right NavCam image (PNG).")],
    rig: Annotated[
        tuple[Path, Path], typer.Option(help="Left and right camera model files (CAHV family).")
    ],
    units: Annotated[str, typer.Option(help="Length unit of the model files: m or mm.")] = "m",
    detector: Annotated[
        Path | None,
        typer.Option(help="Detector ONNX model (default: the shipped int8 flight build)."),
    ] = None,
    threads: Annotated[int, typer.Option(help="onnxruntime threads.")] = 1,
    method: Annotated[
        str,
        typer.Option(help="auto (the shipped network for this rig, else CAHV), cahv or ann."),
    ] = "auto",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Detect the objects of one pair and measure their distances (no Prefect, no store)."""
    from rovervision.camera import CameraModelError, StereoRig, image_size_mismatch, read_model
    from rovervision.detect import Detector, DetectorConfig
    from rovervision.distance_net import shipped_network
    from rovervision.perceive import perceive_pair
    from rovervision.shipped import DETECTOR_FLIGHT, shipped_model

    try:
        models = [read_model(path, units=units) for path in rig]  # type: ignore[arg-type]
        stereo = StereoRig(*models)
        model = Detector(
            detector or shipped_model(DETECTOR_FLIGHT), DetectorConfig(threads=threads)
        )
    except (CameraModelError, ValueError, FileNotFoundError) as err:
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    images = [_image(left), _image(right)]
    for path, image, camera in zip((left, right), images, models, strict=True):
        problem = image_size_mismatch(camera, (image.shape[1], image.shape[0]))
        if problem:
            console.print(f"[red]error:[/red] {path}: {problem}")
            raise typer.Exit(2)
    network = shipped_network(stereo.rig_id) if method != "cahv" else None
    if method not in ("auto", "cahv", "ann") or (method == "ann" and network is None):
        console.print(f"[red]error:[/red] method {method!r}: no network for this rig, or unknown")
        raise typer.Exit(2)
    result = perceive_pair(images[0], images[1], stereo, model, network)
    if as_json:
        rows = [
            {
                k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in asdict(o).items()
            }
            for o in result.objects
        ]
        out = {"objects": rows, "rejected": result.rejected, "milliseconds": result.milliseconds}
        typer.echo(json.dumps(out, indent=2))
        return
    table = Table(title=f"{left.name}: {len(result.objects)} objects (rig frame, metres)")
    for column in (
        "#",
        "class",
        "score",
        "range m",
        "IQR m",
        "X",
        "Y",
        "Z",
        "kp",
        "miss mm",
        "method",
    ):
        table.add_column(column, justify="left" if column == "class" else "right")
    for k, o in enumerate(sorted(result.objects, key=lambda o: o.range_m), 1):
        table.add_row(
            str(k),
            o.cls,
            f"{o.score:.2f}",
            f"{o.range_m:.3f}",
            f"{o.range_q25_m:.2f}-{o.range_q75_m:.2f}",
            f"{o.x_m:.2f}",
            f"{o.y_m:.2f}",
            f"{o.z_m:.2f}",
            str(o.n_keypoints),
            "-" if math.isnan(o.miss_m) else f"{o.miss_m * 1e3:.1f}",
            o.method + (" (beyond training)" if o.beyond_training else ""),
        )
    console.print(table)
    dropped = ", ".join(f"{n} {r.replace('_', ' ')}" for r, n in result.rejected.items() if n)
    detections = sum(map(len, result.detections))
    console.print(f"detections {detections} (left + right); dropped: {dropped or 'none'}")
    console.print(
        "ms: " + ", ".join(f"{stage} {ms:.0f}" for stage, ms in result.milliseconds.items())
    )
