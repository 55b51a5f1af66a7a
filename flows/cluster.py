"""Which Dask cluster a run's parts go to: one already running (its scheduler's address), or
one started for the run on this machine (`local:N`). Kept apart from the flows so that the
command line checks an address without importing Prefect."""

from __future__ import annotations

LOCAL = "local:"
DEFAULT_PART_PAIRS = 16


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
