"""Progress of running tasks, for whoever runs the flow in this process (the CLI's bar).

Prefect parameters must be JSON, so a callback cannot be passed into a flow; a listener
set here sees every report of the tasks running in this process.
"""

from __future__ import annotations

from collections.abc import Callable

_listeners: list[Callable[[str, int, int], None]] = []


def add_listener(listener: Callable[[str, int, int], None]) -> None:
    _listeners.append(listener)


def remove_listener(listener: Callable[[str, int, int], None]) -> None:
    _listeners.remove(listener)


def report_progress(stage: str) -> Callable[[int, int], None]:
    """A progress callback for one stage that tells every listener."""

    def report(done: int, total: int) -> None:
        for listener in tuple(_listeners):  # a listener may remove itself
            listener(stage, done, total)

    return report
