"""`rover-vision synth`: render a synthetic Chandrayaan-3 NavCam drop with its truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from synth.generate import SynthOptions, generate
from synth.rigs import RIG_KINDS

console = Console()


def synth(
    out: Annotated[
        Path,
        typer.Option("--out", help="Folder to write DIR/nav (the drop), DIR/truth and DIR/yolo."),
    ],
    sites: Annotated[int, typer.Option(help="Landing sites (one terrain each).", min=1)] = 2,
    frames: Annotated[
        int, typer.Option(help="Stereo pairs per site, along the rover's path.", min=1)
    ] = 4,
    seed: Annotated[int, typer.Option(help="Same seed and options, same bytes.")] = 0,
    size: Annotated[tuple[int, int], typer.Option(help="Image width and height.")] = (1024, 1024),
    rig: Annotated[str, typer.Option(help=f"Camera rig: {', '.join(RIG_KINDS)}.")] = "isro",
    preview: Annotated[
        bool, typer.Option(help="Also write DIR/preview.png, the left images with truth boxes.")
    ] = False,
    supersample: Annotated[
        bool, typer.Option(help="Four rays a pixel for the picture (slower).")
    ] = False,
) -> None:
    """Render a synthetic NavCam archive drop, laid out as ISRO's, with exact truth beside it."""
    if rig not in RIG_KINDS:
        console.print(
            f"[red]error:[/red] unknown rig {rig!r}; choose one of {', '.join(RIG_KINDS)}"
        )
        raise typer.Exit(2)
    try:
        options = SynthOptions(
            sites=sites,
            frames=frames,
            seed=seed,
            size=tuple(size),
            rig=rig,
            preview=preview,
            supersample=supersample,
        )
    except ValueError as err:
        console.print(f"[red]error:[/red] {err}")
        raise typer.Exit(2) from None
    columns = (
        TextColumn("rendering pairs"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task("synth", total=sites * frames)
        result = generate(
            out, options, progress=lambda done, total: progress.update(task, completed=done)
        )
    console.print(f"wrote {result.pairs} stereo pairs ({result.objects} object views) to {out}")
    console.print(f"  drop:  {result.drop}")
    console.print(f"  truth: {result.truth}")
    console.print(f"  yolo:  {out / 'yolo' / 'data.yaml'}")
    if preview:
        console.print(f"  preview: {out / 'preview.png'}")
