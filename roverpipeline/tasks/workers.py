"""Running a stage's per-pair work on the machine's cores: an ordered map over threads.

The per-pair work of enhance, detect and match is OpenCV and onnxruntime calls, which let
go of the GIL while they run, so threads of one process share the cores without copying
images between processes. Results come back in the order of the items, so what a stage
writes does not depend on how many threads made it.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

_T = TypeVar("_T")
_R = TypeVar("_R")


def ordered_map(
    function: Callable[[_T], _R], items: Iterable[_T], workers: int, ahead: int = 4
) -> Iterator[_R]:
    """`function` of each item, in the items' order, on `workers` threads (in this thread
    when `workers` is 1). At most `ahead` items a worker are taken from `items` before their
    results are taken, so a stage over images holds a few pairs, not the drop; an error is
    raised where its item's result would have come."""
    if workers <= 1:
        yield from map(function, items)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: deque[Future[_R]] = deque()
        try:
            for item in items:
                pending.append(pool.submit(function, item))
                if len(pending) >= workers * ahead:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()
