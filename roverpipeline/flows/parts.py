"""Scale-out: a flow's per-pair stages run in parts of the drop's pairs, as Prefect tasks on a
Dask cluster through prefect-dask's `DaskTaskRunner` (tasks.parts does the splitting and
joining). The cluster is one already running (`ADDRESS`, its scheduler) or one started for
the run on this machine (`local:N`, N worker processes of one thread each: the stages'
OpenCV and onnxruntime calls hold the GIL for parts of their work). The store is what the
workers share, so on a cluster of several machines it is an s3:// store.

The parts run in a subflow of their own, as a flow's task runner is fixed once it runs; the
stages before them (ingest) and after them run in the calling flow.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Mapping
from typing import Any

from prefect import flow

from roverpipeline.flows.cluster import (
    DEFAULT_PART_PAIRS,
    dask_task_runner,
    failing_without_workers,
)
from roverpipeline.schemas import ArtifactRef
from roverpipeline.tasks._stage import Stage, StageResult, config_from_dict
from roverpipeline.tasks.parts import run_in_parts


def _refs_to_json(made: Mapping[str, Any]) -> dict[str, Any]:
    return {
        name: value.to_dict() if isinstance(value, ArtifactRef) else value
        for name, value in made.items()
    }


def _refs_from_json(data: Mapping[str, Any]) -> dict[str, Any]:
    return {
        name: ArtifactRef.from_dict(value) if isinstance(value, Mapping) else value
        for name, value in data.items()
    }


@flow(name="stages-in-parts", log_prints=False)
def stages_in_parts(
    stages: list[tuple[str, dict]], available: dict, store: str, part_pairs: int
) -> dict:
    """Run the stages (each named by its module, with its config as a dict) on the pairs of
    `available` in parts of `part_pairs`; returns what run_in_parts does, as JSON."""
    loaded = []
    for module, conf in stages:
        stage = importlib.import_module(module).stage
        loaded.append((stage, config_from_dict(stage.config, conf)))
    made, counts, results = run_in_parts(loaded, _refs_from_json(available), store, part_pairs)
    return {
        "made": _refs_to_json(made),
        "counts": counts,
        "results": [result.to_dict() for result in results],
    }


def run_on_dask(
    stages: list[tuple[Stage, Any]],
    available: Mapping[str, Any],
    store: str,
    address: str,
    part_pairs: int = DEFAULT_PART_PAIRS,
) -> tuple[dict[str, Any], dict[str, int], list[StageResult]]:
    """`stages` run in parts on the Dask cluster `address`; returns what run_stages does."""
    if part_pairs < 1:
        raise ValueError(f"part_pairs must be >= 1, got {part_pairs}")
    named = [(stage.run.__module__, dataclasses.asdict(conf)) for stage, conf in stages]
    subflow = stages_in_parts.with_options(task_runner=dask_task_runner(address))
    with failing_without_workers(address):
        done = subflow(named, _refs_to_json(available), store, part_pairs)
    results = [StageResult.from_dict(result) for result in done["results"]]
    return _refs_from_json(done["made"]), done["counts"], results
