"""Where a site's reconstruction spends its time: every stage of the reconstruct flow, timed
on one site, with the figures it reaches against the truth.

    python benchmarks/reconstruct.py [--drop D] [--frames 8] [--size 1024] [--poses odometry]

`--drop` is a synthetic drop with its truth; else one site of `--frames` pairs is rendered
(`--seed` 4100) into a temporary folder. The stages run as the flow runs them (each its
`run` on a local store), without Prefect, so the table is the work and the store's I/O only.
A goal line gives issue 38's ratio: the stages after depth against depth.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from roverpipeline.flows.reconstruct import reconstruct_stages
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks.readers import read_poses, read_site_clouds, read_terrain, site_frames
from roverpipeline.training.eval_site import evaluate_site


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--drop", type=Path, help="a synthetic drop (folder holding nav/, truth/)")
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=4100)
    parser.add_argument("--poses", choices=("odometry", "sfm", "truth"), default="odometry")
    args = parser.parse_args()
    console = Console()
    with tempfile.TemporaryDirectory(prefix="rv-reconstruct-") as scratch:
        root = args.drop
        if root is None:
            root = Path(scratch) / "drop"
            options = SynthOptions(
                sites=1,
                frames=args.frames,
                seed=args.seed,
                size=(args.size, args.size),
                supersample=True,  # one ray a pixel aliases the texture: SfM fails on it
            )
            with console.status(f"rendering {args.frames} pairs"):
                generate(root, options)
        store = open_store(str(Path(scratch) / "store"))
        made = {"drop": str(root), "truth": str(root / "truth")}
        timings = []
        for stage, conf in reconstruct_stages(poses=args.poses):
            inputs = {name: made[name] for name in stage.inputs if name in made}
            with console.status(stage.name):
                start = time.perf_counter()
                result = stage.execute(conf, inputs, store)
                timings.append((stage.name, time.perf_counter() - start, result.counts))
            made |= result.outputs
        poses = read_poses(store, made["poses"])
        clouds = read_site_clouds(store, made["site_models"])
        terrain = read_terrain(store, made["terrain"])
        figures = {
            site: evaluate_site(clouds[site], terrain.get(site), poses, order, root / "truth")
            for site, order in site_frames(poses).items()
            if site in clouds
        }
    total = sum(seconds for _, seconds, _ in timings)
    table = Table(
        title=f"reconstruct, {len(poses)} pairs, {args.poses} poses "
        f"({platform.machine()}, {platform.processor() or 'cpu'})"
    )
    for column in ("stage", "seconds", "share", "outcomes"):
        table.add_column(column, justify="left" if column in ("stage", "outcomes") else "right")
    for name, seconds, counts in timings:
        shown = ", ".join(f"{k} {v}" for k, v in counts.items())
        table.add_row(name, f"{seconds:.1f}", f"{seconds / total:.0%}", shown)
    table.add_row("total", f"{total:.1f}", "100%", "")
    console.print(table)
    seconds = {name: spent for name, spent, _ in timings}
    after = sum(seconds.get(name, 0.0) for name in ("place", "fuse", "terrain", "cross_check"))
    if seconds.get("depth"):
        console.print(
            f"goal: (place + fuse + terrain + cross-check) / depth = "
            f"{after / seconds['depth']:.2f} (at most 1); load average {os.getloadavg()[0]:.1f}"
        )
    if not figures:
        console.print("against the truth: no site was fused (the place stage flagged it)")
        return
    scores = Table(title="against the truth")
    scores.add_column("figure")
    for site in figures:
        scores.add_column(site, justify="right")
    for name in next(iter(figures.values())):
        cells = (f"{f[name]:.4g}" if f[name] is not None else "-" for f in figures.values())
        scores.add_row(name, *cells)
    console.print(scores)


if __name__ == "__main__":
    main()
