"""The nightly flow's throughput: pairs a minute, stage by stage, on a 50-pair synthetic drop,
with each stage's share of time in I/O, image coding and Prefect, beside the onboard chain's
own time for the same pairs in the same run.

    python benchmarks/nightly.py [--drop DIR] [--sites 5] [--frames 10] [--size 1024] [--seed 50]
        [--without-truth]

`--drop` is an existing drop; else `--sites` x `--frames` pairs are rendered into a temporary
folder. With `--without-truth` the flow runs on a copy of the drop's nav/ alone, as an archive
delivers it: the run report then has no truth to score the distances against (on a synthetic
drop it has, and that section is most of the report's time). The flow runs under Prefect's
temporary local server (started, with a fresh PREFECT_HOME, before the clock starts) into a
fresh local store. A stage's seconds are the wall time of its task in the flow, its CPU
seconds the process's (all its threads) in that time. Of the wall time:

- I/O: its own thread in the store's reads and writes (Parquet encoding and decoding and the
  sha256 checks included) and reading the drop's files;
- image coding: threads encoding or decoding PNG (cv2.imencode, cv2.imdecode: the drop's
  products, and whatever a stage encodes), in thread-seconds, so with threads side by side
  it can overlap the rest;
- Prefect: the task's time outside the stage's run() (cache keys, states, results).

Where the flow writes a run report after its stages (its functions named `*report*` in
roverpipeline.flows.nightly), that is a row of its own. The flow's row is the flow call's wall time; its
Prefect share is all of it outside the stages' run()s and the report: the tasks' overhead
and the flow run's own (its start and end, its table of outcomes).

Then the onboard chain (rovervision.perceive) runs on the same pairs, read as the store
holds them, on one thread, each pair once after a warm-up: with the flow's detector model
(the same perception: its objects are the flow's) and with the int8 flight build (as it
flies). Overhead is (flow seconds - onboard seconds) / onboard seconds. The goals line gives
the flow's seconds over the one-thread chain's with the flow's detector, and the flow's
seconds outside its stages' run()s (start-up, the report, Prefect's task machinery) as a
share of the flow, with the load average at the end.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from rich import box
from rich.console import Console
from rich.table import Table

ONBOARD_STAGES = ("enhance", "detect", "match", "triangulate")
REPORT = "report"  # the flow's run report, where it writes one: timed as a step of its own


class Clock:
    """Seconds spent, per stage, in its task, in its run(), in I/O on the thread running
    that run(), and in image coding on any thread while it runs."""

    def __init__(self) -> None:
        self.task: dict[str, float] = {}
        self.cpu: dict[str, float] = {}  # CPU seconds of the process in the task, all threads
        self.run: dict[str, float] = {}
        self.io: dict[str, float] = {}
        self.coding: dict[str, float] = {}
        self.current: str | None = None
        self.thread: int | None = None
        self.depth = 0  # I/O calls nest (read_table reads files): the outermost counts
        self._lock = threading.Lock()

    def add(self, into: dict[str, float], stage: str, seconds: float) -> None:
        with self._lock:
            into[stage] = into.get(stage, 0.0) + seconds

    @contextmanager
    def io_call(self) -> Iterator[None]:
        stage = self.current
        counting = stage is not None and threading.get_ident() == self.thread and not self.depth
        self.depth += counting
        start = time.perf_counter()
        try:
            yield
        finally:
            if counting:
                self.depth -= 1
                self.add(self.io, stage, time.perf_counter() - start)

    @contextmanager
    def coding_call(self) -> Iterator[None]:
        stage = self.current
        start = time.perf_counter()
        try:
            yield
        finally:
            if stage is not None:
                self.add(self.coding, stage, time.perf_counter() - start)


def _timed(call: Callable[[], object], function: Callable) -> Callable:
    def timed(*args, **kwargs):
        with call():
            return function(*args, **kwargs)

    timed.__wrapped__ = function
    return timed


def _timed_iterator(clock: Clock, function: Callable) -> Callable:
    def timed(*args, **kwargs):
        items = function(*args, **kwargs)
        while True:
            with clock.io_call():
                try:
                    item = next(items)
                except StopIteration:
                    return
            yield item

    timed.__wrapped__ = function
    return timed


@contextmanager
def instrumented(stages, clock: Clock) -> Iterator[None]:
    """The stages' tasks and run()s, the store's and the drop's file methods and OpenCV's
    image coding timed into `clock` while inside; all put back on leaving."""
    import cv2

    import roverpipeline.storage.drops
    from roverpipeline.storage.store import ArtifactStore

    undo: list[Callable[[], None]] = []

    def patch(owner, name: str, replacement) -> None:
        original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        setattr(owner, name, replacement)
        undo.append(lambda: setattr(owner, name, original))

    store_methods = (
        "read_file",
        "put_file",
        "put_content_addressed",
        "file_exists",
        "list_files",
        "read_table",
        "manifest",
        "catalog",
    )
    for name in store_methods:
        patch(ArtifactStore, name, _timed(clock.io_call, getattr(ArtifactStore, name)))
    patch(ArtifactStore, "iter_tables", _timed_iterator(clock, ArtifactStore.iter_tables))
    patch(
        roverpipeline.storage.drops.Drop,
        "read",
        _timed(clock.io_call, roverpipeline.storage.drops.Drop.read),
    )
    for stage in stages:
        module = __import__(stage.run.__module__, fromlist=["_"])
        if getattr(module, "read_uri", None) is roverpipeline.storage.drops.read_uri:
            patch(module, "read_uri", _timed(clock.io_call, roverpipeline.storage.drops.read_uri))
    patch(
        roverpipeline.storage.drops,
        "read_uri",
        _timed(clock.io_call, roverpipeline.storage.drops.read_uri),
    )
    for name in ("imdecode", "imencode"):
        patch(cv2, name, _timed(clock.coding_call, getattr(cv2, name)))
    for stage in stages:
        patch(stage, "run", _timed_run(stage, clock))
        patch(stage, "task", _timed_task(clock, stage.name, stage.task))
    import roverpipeline.flows.nightly

    for name, function in list(vars(roverpipeline.flows.nightly).items()):
        if REPORT in name and callable(function):  # the run's report, written by the flow
            patch(roverpipeline.flows.nightly, name, _timed_step(clock, REPORT, function))
    try:
        yield
    finally:
        for step in reversed(undo):
            step()


def _timed_task(clock: Clock, name: str, task) -> Callable:
    def timed(*args, **kwargs):
        start, cpu = time.perf_counter(), time.process_time()
        try:
            return task(*args, **kwargs)
        finally:
            clock.add(clock.task, name, time.perf_counter() - start)
            clock.add(clock.cpu, name, time.process_time() - cpu)

    return timed


def _timed_step(clock: Clock, name: str, function: Callable) -> Callable:
    """`function` timed as a step of the flow outside its stages, as a stage is timed
    (no Prefect task: its run is all of it)."""

    def timed(*args, **kwargs):
        if clock.current == name:  # called by the step itself (the report's writer): counted
            return function(*args, **kwargs)
        clock.current, clock.thread = name, threading.get_ident()
        start, cpu = time.perf_counter(), time.process_time()
        try:
            return function(*args, **kwargs)
        finally:
            seconds = time.perf_counter() - start
            for into in (clock.task, clock.run):
                clock.add(into, name, seconds)
            clock.add(clock.cpu, name, time.process_time() - cpu)
            clock.current = clock.thread = None

    return timed


def _timed_run(stage, clock: Clock):
    """The stage's run() timed into `clock` (its task calls it through Stage.execute)."""
    run = stage.run

    def timed_run(*args, **kwargs):
        clock.current, clock.thread = stage.name, threading.get_ident()
        start = time.perf_counter()
        try:
            return run(*args, **kwargs)
        finally:
            clock.add(clock.run, stage.name, time.perf_counter() - start)
            clock.current = clock.thread = None

    return timed_run


def quiet_prefect(home: Path) -> None:
    """Prefect quiet, offline and at home in `home`, as the tests run flows: to be set before
    Prefect is imported, which reads its settings then."""
    os.environ.update(
        PREFECT_HOME=str(home),
        PREFECT_LOCAL_STORAGE_PATH=str(home / "results"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_LOGGING_LEVEL="WARNING",
    )


@contextmanager
def prefect_server() -> Iterator[float]:
    """Prefect's temporary local server (a subprocess on a temporary database), as the tests
    run flows; yields the seconds it took to start and to run a trivial flow, which the
    nightly flow's own time then leaves out."""
    from prefect import flow
    from prefect.testing.utilities import prefect_test_harness

    @flow(name="benchmark-warm-up")
    def warm_up() -> int:
        return 1

    start = time.perf_counter()
    with prefect_test_harness(server_startup_timeout=90):
        warm_up()
        yield time.perf_counter() - start


def onboard(store, made: dict, models: dict[str, str]) -> tuple[dict[str, dict], int]:
    """The onboard chain on the pairs the flow ingested, on one thread, with each of
    `models` (name -> detector file): per name the seconds of each stage summed over the
    pairs, and the objects found; and the number of pairs."""
    import cv2
    import numpy as np

    from roverpipeline.storage.drops import read_uri
    from roverpipeline.tasks.readers import pair_rigs
    from rovervision.detect import Detector, DetectorConfig
    from rovervision.perceive import perceive_pair

    rigs = pair_rigs(store, made["pairs"])
    columns = ["product_id", "source_uri"]
    sources = {
        row["product_id"]: row["source_uri"]
        for row in store.read_table(made["products"], columns=columns).to_pylist()
    }
    columns = ["pair_id", "left_product_id", "right_product_id"]

    def load(product_id: str) -> np.ndarray:
        data = np.frombuffer(read_uri(sources[product_id]), np.uint8)
        return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)

    pairs = [
        (rigs[row["pair_id"]], load(row["left_product_id"]), load(row["right_product_id"]))
        for row in store.read_table(made["pairs"], columns=columns).to_pylist()
        if rigs.get(row["pair_id"]) is not None
    ]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    chains = {}
    try:
        for name, model in models.items():
            detector = Detector(model, DetectorConfig(threads=1))
            if pairs:
                perceive_pair(pairs[0][1], pairs[0][2], pairs[0][0], detector)  # warm
            seconds = dict.fromkeys((*ONBOARD_STAGES, "pair"), 0.0)
            objects = 0
            for rig, left, right in pairs:
                result = perceive_pair(left, right, rig, detector)
                objects += len(result.objects)
                for stage in seconds:
                    seconds[stage] += result.milliseconds[stage] / 1e3
            chains[name] = {"seconds": seconds, "objects": objects}
    finally:
        cv2.setNumThreads(threads)
    return chains, len(pairs)


def nightly_stages() -> list:
    """The nightly flow's stages, in its order."""
    from roverpipeline.tasks import detect, enhance, ingest, match, triangulate

    return [module.stage for module in (ingest, enhance, detect, match, triangulate)]


def run_flow(drop: Path, store: Path, console: Console) -> tuple[dict, float, float, Clock]:
    """The nightly flow on `drop` into `store`, instrumented: its result, its seconds, the
    process's CPU seconds in it and the clock of its stages."""
    from roverpipeline.flows.nightly import nightly

    clock = Clock()
    with console.status("nightly flow"), instrumented(nightly_stages(), clock):
        start, cpu = time.perf_counter(), time.process_time()
        result = nightly(drop=str(drop), store=str(store))
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    return result, seconds, cpu, clock


def goals(flow_seconds: float, clock: Clock, stages, chain_seconds: float) -> str:
    """The issue's two goals as this run measured them: the flow's time against the one-thread
    chain's with the flow's detector (at most 0.67), and the share of the flow outside its
    stages' run()s, the report and Prefect's task machinery included (at most 10 %)."""
    inside = sum(clock.run.get(stage.name, 0.0) for stage in stages)
    ratio = flow_seconds / chain_seconds if chain_seconds > 0 else float("nan")
    return (
        f"goals: flow / one-thread chain (flow's detector) = {ratio:.2f} (at most 0.67); "
        f"outside the stages = {flow_seconds - inside:.2f} s, "
        f"{_share(flow_seconds - inside, flow_seconds)} of the flow (at most 10 %); "
        f"load average {os.getloadavg()[0]:.1f}"
    )


def _share(part: float, whole: float) -> str:
    return f"{part / whole:.0%}" if whole > 0 else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drop", type=Path, help="an existing drop (else one is rendered)")
    parser.add_argument("--sites", type=int, default=5)
    parser.add_argument("--frames", type=int, default=10, help="pairs a site")
    parser.add_argument("--size", type=int, default=1024, help="image side, pixels")
    parser.add_argument("--seed", type=int, default=50)
    parser.add_argument(
        "--without-truth",
        action="store_true",
        help="run on a copy of the drop's nav/ alone, as an archive delivers it: the report "
        "then has no truth to score the distances against",
    )
    args = parser.parse_args()
    console = Console(width=max(Console().width, 120))
    with tempfile.TemporaryDirectory(prefix="rv-nightly-bench-") as scratch:
        quiet_prefect(Path(scratch) / "prefect")
        from roverpipeline.schemas import ArtifactRef
        from roverpipeline.storage import open_store
        from roverpipeline.tasks.detect import DetectConfig
        from rovervision.shipped import DETECTOR_FLIGHT, shipped_model

        drop = args.drop
        if drop is None:
            from roverpipeline.synth.generate import SynthOptions, generate

            drop = Path(scratch) / "drop"
            options = SynthOptions(
                sites=args.sites, frames=args.frames, seed=args.seed, size=(args.size,) * 2
            )
            with console.status(f"rendering {args.sites * args.frames} pairs"):
                generate(drop, options)
        if args.without_truth:
            copy = Path(scratch) / "archive-drop"
            shutil.copytree(drop / "nav" if (drop / "nav").is_dir() else drop, copy / "nav")
            drop = copy
        from roverpipeline.reports.truth import truth_beside

        truth = truth_beside(str(drop))  # the report scores the distances against it
        console.print("starting Prefect's temporary server")
        with prefect_server() as server:
            result, flow_seconds, flow_cpu, clock = run_flow(drop, Path(scratch) / "store", console)
        made = {
            name: ArtifactRef.from_dict(ref)
            for name, ref in result.items()
            if isinstance(ref, dict) and "key" in ref
        }
        models = {
            "flow's detector": DetectConfig().model,
            "int8 flight build": str(shipped_model(DETECTOR_FLIGHT)),
        }
        with console.status("onboard chain"):
            chains, chain_pairs = onboard(open_store(str(Path(scratch) / "store")), made, models)
    stages = nightly_stages()
    pairs = result["counts"].get("pairs", 0)
    same = chains["flow's detector"]["seconds"]
    scored = "with its truth beside it" if truth else "without truth, as an archive delivers it"
    table = Table(
        title=f"nightly flow, {pairs} pairs of {args.size}x{args.size} ({platform.machine()}, "
        f"{os.cpu_count()} cores), the drop {scored}; Prefect's server started in {server:.1f} s",
        box=box.MARKDOWN,
    )
    columns = (
        "stage",
        "seconds",
        "CPU s",
        "ms/pair",
        "pairs/min",
        "I/O",
        "image coding",
        "Prefect",
    )
    for column in (*columns, "onboard ms/pair"):
        table.add_column(column, justify="left" if column == "stage" else "right")

    def add_row(name: str, seconds: float, cpu: float, run, io, coding, own) -> None:
        table.add_row(
            name,
            f"{seconds:.2f}",
            f"{cpu:.2f}",
            f"{1e3 * seconds / pairs:.0f}" if pairs else "-",
            f"{60 * pairs / seconds:.0f}" if seconds > 0 else "-",
            _share(io, seconds),
            _share(coding, seconds),
            _share(seconds - run, seconds),
            f"{1e3 * own / chain_pairs:.1f}" if own is not None and chain_pairs else "",
        )

    for name in [stage.name for stage in stages] + ([REPORT] if REPORT in clock.task else []):
        add_row(
            name,
            clock.task.get(name, 0.0),
            clock.cpu.get(name, 0.0),
            clock.run.get(name, 0.0),
            clock.io.get(name, 0.0),
            clock.coding.get(name, 0.0),
            same.get(name),
        )
    add_row(
        "flow",
        flow_seconds,
        flow_cpu,
        sum(clock.run.values()),
        sum(clock.io.values()),
        sum(clock.coding.values()),
        same["pair"],
    )
    console.print(table)
    stages_seconds = sum(clock.task.get(stage.name, 0.0) for stage in stages)
    console.print(
        f"flow: {60 * pairs / flow_seconds:.0f} pairs/min, {flow_seconds:.2f} s for {pairs} "
        f"pairs ({result['counts'].get('objects', 0)} objects); its stages' tasks alone: "
        f"{60 * pairs / stages_seconds:.0f} pairs/min, {stages_seconds:.2f} s",
        soft_wrap=True,
    )
    console.print(goals(flow_seconds, clock, stages, same["pair"]), soft_wrap=True)
    for name, chain in chains.items():
        seconds = chain["seconds"]["pair"]
        line = (
            f"onboard chain, {name}: {1e3 * seconds / max(chain_pairs, 1):.1f} ms/pair, "
            f"{seconds:.2f} s for {chain_pairs} pairs ({chain['objects']} objects, one thread)"
        )
        if seconds > 0:
            line += (
                f"; overhead (flow - onboard) / onboard = {(flow_seconds - seconds) / seconds:.2f}"
            )
        console.print(line, soft_wrap=True)


if __name__ == "__main__":
    main()
