"""The nightly flow: a new archive drop in, products and pairs (and, as stages join, the
objects and their distances) out. Its first stage is ingest."""

from __future__ import annotations

from dataclasses import asdict

from prefect import flow
from prefect.artifacts import create_table_artifact

from tasks.enhance import EnhanceConfig, enhance
from tasks.ingest import IngestConfig, ingest


@flow(name="nightly", log_prints=False)
def nightly(drop: str, store: str, pair_window_s: float = 120.0) -> dict:
    """Ingest `drop` (a folder or s3:// prefix holding nav/) into `store`, then enhance its pairs."""
    result = ingest(asdict(IngestConfig(pair_window_s=pair_window_s)), drop, store)
    enhanced = enhance(asdict(EnhanceConfig()), result["pairs"], store)
    result = {
        **result,
        "enhanced": enhanced,
        "counts": {**result["counts"], "images_enhanced": enhanced["rows"]},
    }
    rows = [{"outcome": name, "count": count} for name, count in sorted(result["counts"].items())]
    create_table_artifact(key="nightly-outcomes", table=rows, description=f"nightly run on {drop}")
    return result
