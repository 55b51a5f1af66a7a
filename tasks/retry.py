"""Retry policy of every task: retry on I/O failures only, never on bad data."""

from __future__ import annotations

IO_ERRORS = (OSError, ConnectionError, TimeoutError)


def failed_on_io(task, task_run, state) -> bool:
    """Prefect retry_condition_fn: True when the failure was an I/O error."""
    return isinstance(state.result(raise_on_failure=False), IO_ERRORS)
