"""The depth stage's memory against the number of pairs it is given.

    python benchmarks/depth_memory.py [--frames 4 16 32] [--size 1024] [--no-mono] [--work DIR]

For each count, one site of that many rendered pairs (1024x1024, `--seed` 5) goes through the
stages before depth, then the depth stage runs (with the shipped monocular network unless
`--no-mono`) in a fresh process of its own, so that no other stage's memory or warm caches
reach it. A thread samples the process's resident memory every 20 ms while the stage runs: the
table gives the peak it added over the first and over the second half of the stage's pairs (a
stage that streams holds as much in the second half as in the first, however many pairs
come), the high-water mark the call added (Linux's VmHWM, reset before it) and the seconds.
`--work` keeps the drops and stores, so a second run renders nothing.
"""

from __future__ import annotations

import argparse
import multiprocessing
import platform
import shutil
import tempfile
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from rich.console import Console
from rich.table import Table

from roverpipeline.flows.reconstruct import reconstruct_stages
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions, generate
from roverpipeline.tasks import depth

SAMPLE_S = 0.02


def _status_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) / 1024
    raise KeyError(field)


def _in_fresh_process(function, *args):
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=context, max_tasks_per_child=1) as pool:
        return pool.submit(function, *args).result()


def _stage_outputs(name: str, inputs: dict, store_uri: str) -> dict:
    stage, conf = {s.name: (s, c) for s, c in reconstruct_stages()}[name]
    return stage.execute(conf, inputs, open_store(store_uri)).outputs


def prepare(work: Path, frames: int, seed: int, size: int) -> tuple[dict, str]:
    """The drop of `frames` pairs and a store holding every stage's output before depth."""
    drop = work / f"drop-{frames}-{size}"
    if not (drop / "truth" / "options.json").is_file():
        generate(drop, SynthOptions(sites=1, frames=frames, seed=seed, size=(size, size)))
    store_uri = str(work / f"store-{frames}-{size}")
    made: dict = {"drop": str(drop)}
    for stage, _ in reconstruct_stages():
        if stage.name == depth.STAGE:
            break
        inputs = {n: made[n] for n in stage.inputs if n in made}
        made |= _in_fresh_process(_stage_outputs, stage.name, inputs, store_uri)
    return {n: made[n] for n in depth.INPUTS}, store_uri


def measured_depth(conf: depth.DepthConfig, inputs: dict, store_uri: str) -> dict:
    """The depth stage's run with its memory sampled (in the process calling it)."""
    store = open_store(store_uri)
    samples: list[tuple[float, float]] = []
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            samples.append((time.perf_counter(), _status_mib("VmRSS")))
            time.sleep(SAMPLE_S)

    Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the present VmRSS
    base = _status_mib("VmRSS")
    sampler = threading.Thread(target=sample, daemon=True)
    start = time.perf_counter()
    sampler.start()
    depth.stage.execute(conf, inputs, store)
    seconds = time.perf_counter() - start
    done.set()
    sampler.join()
    middle = start + seconds / 2
    first = [rss for at, rss in samples if at < middle]
    second = [rss for at, rss in samples if at >= middle]
    return {
        "seconds": seconds,
        "first_half_mib": max(first, default=base) - base,
        "second_half_mib": max(second, default=base) - base,
        "peak_mib": _status_mib("VmHWM") - base,
        "base_mib": base,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, nargs="+", default=[4, 16, 32])
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--size", type=int, default=1024, help="the frames' width and height")
    parser.add_argument("--no-mono", action="store_true", help="stereo alone")
    parser.add_argument("--work", type=Path, help="keep the drops and stores here (reused)")
    args = parser.parse_args()
    conf = depth.DepthConfig(mono=None if args.no_mono else "mono")
    console = Console()
    table = Table(title=f"depth stage memory, {'stereo' if args.no_mono else 'stereo + mono'}")
    for column in ("pairs", "seconds", "first half MiB", "second half MiB", "peak MiB", "base"):
        table.add_column(column, justify="right")
    with tempfile.TemporaryDirectory(prefix="rv-depth-memory-") as scratch:
        work = args.work or Path(scratch)
        work.mkdir(parents=True, exist_ok=True)
        for frames in args.frames:
            inputs, store_uri = prepare(work, frames, args.seed, args.size)
            # a copy of the store each run, so that a kept store's depth artifact is made again
            run_store = Path(f"{store_uri}-depth")
            shutil.rmtree(run_store, ignore_errors=True)
            shutil.copytree(store_uri, run_store)
            try:
                got = _in_fresh_process(measured_depth, conf, inputs, str(run_store))
            finally:
                shutil.rmtree(run_store, ignore_errors=True)
            table.add_row(
                str(frames),
                f"{got['seconds']:.1f}",
                f"+{got['first_half_mib']:.0f}",
                f"+{got['second_half_mib']:.0f}",
                f"+{got['peak_mib']:.0f}",
                f"{got['base_mib']:.0f}",
            )
    console.print(table)
    console.print(f"machine: {platform.machine()}; resident memory sampled every {SAMPLE_S} s")


if __name__ == "__main__":
    main()
