"""The Dask path on a cluster started as a user starts one: `dask scheduler` and `dask worker`
as processes of their own, in a folder holding a `storage/` of theirs. A worker killed in the
middle of a run leaves a run that completes or fails cleanly and a re-run with the artifacts
of a clean run; a cluster with every worker lost fails the run instead of waiting for ever."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

import roverpipeline.flows.cluster
from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import open_store
from roverpipeline.synth.generate import SynthOptions

PER_PAIR = ("enhanced", "detections", "matches", "match_rejections", "objects")
DASK = str(Path(sys.executable).with_name("dask"))


@pytest.fixture(scope="module")
def drop(synth_drop) -> Path:
    return synth_drop(SynthOptions(sites=1, frames=3, seed=37, size=(256, 256)))


@pytest.fixture(scope="module")
def whole(prefect_api, drop, tmp_path_factory) -> tuple[Path, dict]:
    """A clean run of the drop in one piece: what every run in parts must give."""
    from roverpipeline.flows.nightly import nightly

    store = tmp_path_factory.mktemp("whole") / "store"
    with prefect_api.active():
        return store, nightly(drop=str(drop), store=str(store))


def _wait_for(found, what: str, processes: list[subprocess.Popen]):
    """`found()` once true; a process of the cluster that died first fails the test."""
    while not (value := found()):
        for process in processes:
            if process.poll() is not None:
                raise RuntimeError(f"{what}: {process.args[:2]} ended ({process.returncode})")
        time.sleep(0.2)
    return value


@pytest.fixture()
def cluster(tmp_path):
    """A scheduler and two single-threaded workers without nannies (a killed worker stays
    dead), each started from a folder holding a `storage/` folder, as a worker's spill
    folder would: it must not stand in for the pipeline's `storage` package."""
    from distributed import Client

    home = tmp_path / "cluster"
    (home / "storage").mkdir(parents=True)
    env = {**os.environ, "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    scheduler_file = home / "scheduler.json"
    common = ["--no-dashboard"]
    scheduler = subprocess.Popen(
        [DASK, "scheduler", "--port", "0", "--scheduler-file", str(scheduler_file), *common],
        cwd=home,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    processes = [scheduler]
    try:
        _wait_for(scheduler_file.is_file, "scheduler", processes)
        address = json.loads(_wait_for(scheduler_file.read_text, "scheduler", processes))
        address = address["address"]
        workers = [
            subprocess.Popen(
                [
                    DASK,
                    "worker",
                    address,
                    "--nthreads",
                    "1",
                    "--no-nanny",
                    *common,
                    "--local-directory",
                    str(home / f"scratch-{n}"),
                    "--name",
                    f"worker-{n}",
                ],
                cwd=home,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            for n in range(2)
        ]
        processes += workers
        with Client(address, timeout="30s") as client:
            _wait_for(lambda: len(client.scheduler_info()["workers"]) == 2, "workers", processes)
        yield address, workers
    finally:
        for process in processes:
            process.kill()
            process.wait()


def _kill_when_a_part_is_committed(store: Path, workers: list[subprocess.Popen]) -> None:
    """Kill `workers` (SIGKILL) as soon as the run has committed its first part."""

    def watch() -> None:
        while not any((store / "artifacts").glob("*.part/*/_manifest*")):
            if all(worker.poll() is not None for worker in workers):
                return
            time.sleep(0.05)
        for worker in workers:
            worker.send_signal(signal.SIGKILL)

    threading.Thread(target=watch, daemon=True).start()


def _rows(store: Path, ref: dict) -> list[dict]:
    table = open_store(str(store)).read_table(ArtifactRef.from_dict(ref)).to_pylist()
    return sorted(table, key=lambda row: json.dumps(row, sort_keys=True, default=str))


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.timeout(600)
def test_a_worker_killed_mid_run_leaves_a_run_that_a_rerun_completes(
    prefect_server, drop, whole, cluster, tmp_path
):
    from roverpipeline.flows.nightly import nightly

    address, workers = cluster
    store = tmp_path / "store"
    _kill_when_a_part_is_committed(store, workers[:1])
    # the run may complete (Dask reruns the lost worker's tasks) or fail cleanly
    with contextlib.suppress(Exception):
        nightly(drop=str(drop), store=str(store), dask=address, part_pairs=1)
    assert workers[0].poll() is not None  # the worker was killed during the run
    again = nightly(drop=str(drop), store=str(store), dask=address, part_pairs=1)
    clean_store, clean = whole
    for name in PER_PAIR:
        assert again[name]["key"] == clean[name]["key"], name
        assert _rows(store, again[name]) == _rows(clean_store, clean[name]), name
    assert again["counts"] == clean["counts"]


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.timeout(600)
def test_a_cluster_with_every_worker_lost_fails_the_run(
    prefect_server, drop, cluster, tmp_path, monkeypatch
):
    """The run's tasks fail once the cluster has had no worker for the limit (here 5 s, so
    the test is short; NO_WORKERS_TIMEOUT_S otherwise); pytest-timeout ends a hang."""
    from roverpipeline.flows.nightly import nightly

    monkeypatch.setattr(roverpipeline.flows.cluster, "NO_WORKERS_TIMEOUT_S", 5.0)
    address, workers = cluster
    store = tmp_path / "store"
    _kill_when_a_part_is_committed(store, workers)
    with pytest.raises(Exception):  # noqa: B017 - Dask's and Prefect's error types vary
        nightly(drop=str(drop), store=str(store), dask=address, part_pairs=1)
    assert all(worker.poll() is not None for worker in workers)
