"""Synthetic archive speed: seconds per 1024x1024 stereo pair with its truth, on this machine.

Renders a drop (default: 2 sites x 5 pairs, the ISRO rig) and prints, per site, the
time to build the site (terrain, objects, ray-casting BVH) and each pair's time (two
renders, sensor, PNG, truth maps, object truth), then the totals.

    python benchmarks/render.py [--sites 2] [--frames 5] [--size 1024 1024] [--rig isro]
                                [--supersample]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from roverpipeline.synth.generate import SynthOptions, generate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sites", type=int, default=2)
    parser.add_argument("--frames", type=int, default=5)
    parser.add_argument("--size", type=int, nargs=2, default=(1024, 1024))
    parser.add_argument("--rig", default="isro")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--supersample", action="store_true", help="four rays a pixel")
    args = parser.parse_args()
    options = SynthOptions(
        sites=args.sites,
        frames=args.frames,
        seed=args.seed,
        size=tuple(args.size),
        rig=args.rig,
        supersample=args.supersample,
    )
    stamps: list[float] = []
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        generate(
            Path(folder), options, progress=lambda done, total: stamps.append(time.perf_counter())
        )
        total = time.perf_counter() - start
    table = Table(
        title=f"synth: {args.sites} sites x {args.frames} pairs, {args.size[0]}x{args.size[1]}, "
        f"rig {args.rig}{', supersampled' if args.supersample else ''}"
    )
    for column in (
        "site",
        "first pair (incl. site build)",
        "later pairs, median",
        "later pairs, max",
    ):
        table.add_column(column, justify="right")
    previous = start
    steady = []
    for site in range(args.sites):
        times = []
        for _ in range(args.frames):
            stamp = stamps.pop(0)
            times.append(stamp - previous)
            previous = stamp
        later = sorted(times[1:])
        steady += later
        median = later[len(later) // 2] if later else float("nan")
        table.add_row(
            str(site),
            f"{times[0]:.2f} s",
            f"{median:.2f} s",
            f"{max(later, default=float('nan')):.2f} s",
        )
    console = Console()
    console.print(table)
    pairs = args.sites * args.frames
    steady.sort()
    console.print(
        f"per pair: {steady[len(steady) // 2]:.2f} s median after a site is built; "
        f"{total / pairs:.2f} s on average over the whole drop ({total:.1f} s for {pairs} pairs, writing included)"
    )


if __name__ == "__main__":
    main()
