"""Running the per-pair stages of a flow in parts, as many Prefect tasks at once as its task
runner allows (a Dask cluster's workers through prefect-dask), then joining each stage's
parts into the one artifact the stage makes when it runs whole.

The stages are not written for parts: each part runs the stage's own `run` on a part of the
pairs, through a view of the store (`PartStore`) that keeps the artifacts of the stages run
in parts under a stage name of their own (`<stage>.part`), keyed as the stage keys them.
So the store's catalogs of the stages themselves hold whole artifacts only, and a part done
before a crash is found done. Joining writes no data: the whole artifact's manifest lists
the parts' files, under the key the stage computes from the whole inputs, and it holds the
same rows as the artifact of a run in one piece. A later run in one piece finds it done.

A stage found whole (a run that died after it) still hands its parts to the parts of the
next stage that must run: they are run again, found done, or made for the first time where
a run in one piece made the whole (its whole is left as it is).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import pyarrow as pa
from prefect import task

from roverpipeline.schemas import PAIRS, ArtifactRef, get_spec
from roverpipeline.storage import ArtifactStore, ArtifactWriter, open_store
from roverpipeline.tasks._stage import (
    Stage,
    StageResult,
    _inputs_from_json,
    _inputs_to_json,
    config_from_dict,
    failed_on_io,
)
from roverpipeline.tasks.progress import report_progress
from rovervision import __version__

PART = ".part"
PAIRS_STAGE = "pairs"


def part_stage(stage: str) -> str:
    """Where the parts of `stage`'s artifacts are kept."""
    return f"{stage}{PART}"


class PartStore:
    """The store as a stage running on a part of the pairs sees it: artifacts named by their
    stage are read and written under its part stage, except those of the stages in `whole`
    (what the parts share: the products, the whole pairs); all else is the store."""

    def __init__(self, store: ArtifactStore, whole: Sequence[str]) -> None:
        self._store = store
        self._whole = frozenset(whole)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._store, name)

    def _where(self, stage: str) -> str:
        return stage if stage in self._whole else part_stage(stage)

    def exists(self, stage_or_ref: str | ArtifactRef, key: str | None = None) -> bool:
        if isinstance(stage_or_ref, ArtifactRef):
            return self._store.exists(stage_or_ref)
        return self._store.exists(self._where(stage_or_ref), key)

    def manifest(self, stage_or_ref: str | ArtifactRef, key: str | None = None):
        if isinstance(stage_or_ref, ArtifactRef):
            return self._store.manifest(stage_or_ref)
        return self._store.manifest(self._where(stage_or_ref), key)

    def ref(self, stage: str, key: str) -> ArtifactRef:
        return self._store.ref(self._where(stage), key)

    def writer(self, stage: str, spec, **options) -> ArtifactWriter:
        options.setdefault("code_version", __version__)
        options.setdefault("inputs", ())
        options.setdefault("partition_by", ())
        if stage in self._whole:
            return self._store.writer(stage, spec, **options)
        return ArtifactWriter(self._store, part_stage(stage), spec, keyed_as=stage, **options)


def _run_part(module: str, conf: dict, inputs: dict, store_uri: str, whole: list[str]) -> dict:
    """Run the stage of `module` on one part. The stage is found by its module's name, so a
    Dask worker imports it rather than unpickling it."""
    stage = importlib.import_module(module).stage
    view = PartStore(open_store(store_uri), whole)
    result = stage.execute(config_from_dict(stage.config, conf), _inputs_from_json(inputs), view)
    return result.to_dict()


def _part_task(stage: Stage):
    """The Prefect task running `stage` on one part (its task runs are named by the stage)."""
    return task(
        name=f"{stage.name}-part",
        retries=2,
        retry_delay_seconds=[2, 10],
        retry_condition_fn=failed_on_io,
    )(_run_part)


def split_pairs(store: ArtifactStore, pairs: ArtifactRef, part_pairs: int) -> list[ArtifactRef]:
    """The pairs artifact cut into parts of at most `part_pairs` pairs, in its row order,
    each an artifact of the `pairs.part` stage (committed once, found done after)."""
    table = store.read_table(pairs)
    count = max(1, math.ceil(table.num_rows / part_pairs))
    parts = []
    for index in range(count):
        rows = table.slice(index * part_pairs, part_pairs)
        with ArtifactWriter(
            store,
            part_stage(PAIRS_STAGE),
            PAIRS,
            stage_version=1,
            params={"part": index, "parts": count, "part_pairs": part_pairs},
            inputs=[pairs],
            partition_by=(),
            code_version=__version__,
        ) as out:
            out.write(rows if rows.num_rows else pa.Table.from_pylist([], schema=PAIRS.schema))
        parts.append(out.ref)
    return parts


def join_parts(
    store: ArtifactStore, stage: str, parts: Sequence[ArtifactRef], whole: Mapping[str, str]
) -> tuple[ArtifactRef, bool]:
    """One artifact of `stage` listing the files of its `parts`, its inputs the whole
    artifacts whose parts the parts were made from (`whole`: part key -> whole key); and
    whether it was written now (False: it was committed already)."""
    manifests = [store.manifest(ref) for ref in parts]
    first = manifests[0]
    for other in manifests[1:]:
        if (other.params, other.stage_version, other.schema_name) != (
            first.params,
            first.stage_version,
            first.schema_name,
        ):
            raise ValueError(f"the parts of {stage} were made with different parameters")
    with ArtifactWriter(
        store,
        stage,
        get_spec(first.schema_name),
        stage_version=first.stage_version,
        params=json.loads(first.params),
        inputs=[whole.get(key, key) for key in first.inputs],
        partition_by=first.partition_by,
        code_version=first.code_version,
    ) as out:
        written = not out.committed
        for manifest in manifests:
            out.adopt(manifest.files)
    return out.ref, written


def run_in_parts(
    stages: list[tuple[Stage, Any]],
    available: Mapping[str, Any],
    store_uri: str,
    part_pairs: int,
) -> tuple[dict[str, Any], dict[str, int], list[StageResult]]:
    """Run `stages` (each taking the pairs, or what a stage before it made from them) as
    `run_stages` does, each stage's parts submitted at once to the flow's task runner; the
    artifacts, counts and results are those of the stages run whole."""
    store = open_store(store_uri)
    made: dict[str, Any] = dict(available)
    counts: dict[str, int] = {}
    results: list[StageResult] = []
    shared = tuple({ref.stage for ref in made.values() if isinstance(ref, ArtifactRef)})
    pairs = made[PAIRS_STAGE]
    part_made = [{**made, PAIRS_STAGE: ref} for ref in split_pairs(store, pairs, part_pairs)]
    whole_of = {ref[PAIRS_STAGE].key: pairs.key for ref in part_made}
    whole_only: list[tuple[Stage, Any]] = []  # found whole, their parts not handed on yet
    for stage, conf in stages:
        done = _whole_if_done(stage, conf, made, store)
        if done is None:
            for earlier, earlier_conf in whole_only:  # whose parts this stage's parts read
                parts = _run_parts(earlier, earlier_conf, part_made, store_uri, shared, pairs.rows)
                _hand_on(parts, part_made, made, whole_of)
            whole_only = []
            done = _run_parts(stage, conf, part_made, store_uri, shared, pairs.rows)
            for index, result in enumerate(done):
                part_made[index].update(result.outputs)
            wrote = not all(result.reused for result in done)
            for name in done[0].outputs:
                parts = [result.outputs[name] for result in done]
                joined, written = join_parts(
                    store, parts[0].stage.removesuffix(PART), parts, whole_of
                )
                whole_of.update({ref.key: joined.key for ref in parts})
                wrote = wrote or written
            found = stage.execute(conf, {n: made[n] for n in stage.inputs}, store)
            if not found.reused:
                raise RuntimeError(f"the joined parts of {stage.name} are not its artifact")
            done = dataclasses.replace(found, reused=not wrote)
        else:
            whole_only.append((stage, conf))
        made.update(done.outputs)
        counts.update(done.counts)
        results.append(done)
    return made, counts, results


def _hand_on(
    parts: list[StageResult],
    part_made: list[dict[str, Any]],
    made: Mapping[str, Any],
    whole_of: dict[str, str],
) -> None:
    """The parts of a stage found whole given to the next stages' parts, each mapped to the
    whole artifact (`made`) for joining what is made from them."""
    for index, result in enumerate(parts):
        part_made[index].update(result.outputs)
        whole_of.update({ref.key: made[name].key for name, ref in result.outputs.items()})


def _whole_if_done(
    stage: Stage, conf: Any, made: Mapping[str, Any], store: ArtifactStore
) -> StageResult | None:
    """The stage's result if its whole artifact is committed (a run that finished), else None."""
    inputs = {name: made[name] for name in stage.inputs}
    output_key = stage.key(conf, inputs, store)
    if not store.exists(stage.artifact, output_key):
        return None
    return stage.execute(conf, inputs, store, output_key=output_key)


def _run_parts(
    stage: Stage,
    conf: Any,
    part_made: list[dict[str, Any]],
    store_uri: str,
    whole: tuple[str, ...],
    total_pairs: int,
) -> list[StageResult]:
    """Submit one task per part, wait for all, and report progress as they end."""
    part_task = _part_task(stage)
    futures = [
        part_task.submit(
            stage.run.__module__,
            dataclasses.asdict(conf),
            _inputs_to_json({name: inputs[name] for name in stage.inputs}),
            store_uri,
            list(whole),
        )
        for inputs in part_made
    ]
    progress = report_progress(stage.name)
    results, done_pairs = [], 0
    for future, inputs in zip(futures, part_made):
        results.append(StageResult.from_dict(future.result()))
        done_pairs += inputs[PAIRS_STAGE].rows
        progress(done_pairs, total_pairs)
    return results
