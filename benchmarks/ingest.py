"""Ingest speed: products per second for a drop of 200 synthetic 1024x1024 products.

Renders the drop once (10 sites x 10 pairs; or pass --drop to reuse one), then times the
ingest stage on it into an empty local store (every label parsed, every PNG decoded and
hashed, pairs made), and once more on the same drop (nothing new: the committed artifact
is found).

    python benchmarks/ingest.py [--drop DIR] [--sites 10] [--frames 10]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks.ingest import IngestConfig, stage


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--drop", type=Path, help="an existing drop to ingest (else one is rendered)"
    )
    parser.add_argument("--sites", type=int, default=10)
    parser.add_argument("--frames", type=int, default=10)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        drop = args.drop
        if drop is None:
            drop = Path(folder) / "drop"
            start = time.perf_counter()
            generate(drop, SynthOptions(sites=args.sites, frames=args.frames, seed=123))
            print(f"rendered the drop in {time.perf_counter() - start:.0f} s")
        store = open_store(str(Path(folder) / "store"))
        table = Table(title=f"ingest of {drop}")
        for column in ("run", "products written", "pairs written", "seconds", "products/s"):
            table.add_column(column, justify="right" if column != "run" else "left")
        for name in ("first (empty store)", "again (nothing new)"):
            start = time.perf_counter()
            result = stage.execute(IngestConfig(), {"drop": str(drop)}, store)
            seconds = time.perf_counter() - start
            products = 0 if result.reused else result.outputs["products"].rows
            pairs = 0 if result.reused else result.outputs["pairs"].rows
            rate = f"{products / seconds:.0f}" if products else "-"
            table.add_row(name, str(products), str(pairs), f"{seconds:.2f}", rate)
        Console().print(table)


if __name__ == "__main__":
    main()
