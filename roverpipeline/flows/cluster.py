"""Which Dask cluster a run's parts go to: one already running (its scheduler's address), or
one started for the run on this machine (`local:N`). Kept apart from the flows so that the
command line checks an address without importing Prefect."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

LOCAL = "local:"
DEFAULT_PART_PAIRS = 16
# a run whose cluster has no worker left for this long fails (Dask's scheduler would keep its
# tasks waiting for a worker forever)
NO_WORKERS_TIMEOUT_S = 60.0


def check_dask_address(address: str) -> str:
    """`address` if it names a cluster (`local:N` with N >= 1, or a scheduler's address),
    else a ValueError saying what is expected."""
    if address.startswith(LOCAL):
        workers = address[len(LOCAL) :]
        if not workers.isdigit() or int(workers) < 1:
            raise ValueError(f"--dask {address}: local:N needs N, a number of workers >= 1")
        return address
    host = address.split("://", 1)[-1]
    if not host or ":" not in host:
        raise ValueError(
            f"--dask {address}: give a scheduler's address (tcp://HOST:PORT) or local:N"
        )
    return address


def dask_task_runner(address: str):
    """The task runner of a run on the cluster `address` (see check_dask_address)."""
    from prefect_dask import DaskTaskRunner

    check_dask_address(address)
    if address.startswith(LOCAL):
        return DaskTaskRunner(
            cluster_kwargs={
                "n_workers": int(address[len(LOCAL) :]),
                "threads_per_worker": 1,
                "processes": True,
                "dashboard_address": None,
            }
        )
    return DaskTaskRunner(address=address)


def _set_no_workers_timeout(dask_scheduler, seconds: float) -> None:
    """On the scheduler: its tasks fail after `seconds` with no worker to run them (only where
    it had no such limit of its own)."""
    if dask_scheduler.no_workers_timeout is None:
        dask_scheduler.no_workers_timeout = seconds


@contextmanager
def failing_without_workers(address: str, seconds: float | None = None) -> Iterator[None]:
    """Inside, the cluster `address` fails a run's tasks once it has had no worker for
    `seconds` (NO_WORKERS_TIMEOUT_S unless given): a cluster started for the run is made so;
    a running one's scheduler is given that limit, unless it has one."""
    import dask

    seconds = NO_WORKERS_TIMEOUT_S if seconds is None else seconds

    if address.startswith(LOCAL):
        with dask.config.set({"distributed.scheduler.no-workers-timeout": f"{seconds}s"}):
            yield
        return
    from distributed import Client

    with Client(address, timeout="30s") as client:
        client.run_on_scheduler(_set_no_workers_timeout, seconds=seconds)
    yield
