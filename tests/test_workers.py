"""roverpipeline.tasks.workers: the ordered map the per-pair stages run their pairs through."""

from __future__ import annotations

import threading
import time

import pytest

from roverpipeline.tasks.workers import ordered_map


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_results_come_in_the_items_order_however_long_each_takes(workers):
    def slow(item: int) -> tuple[int, int]:
        time.sleep(0.002 * (item % 3))
        return item, threading.get_ident()

    done = list(ordered_map(slow, range(20), workers))
    assert [item for item, _ in done] == list(range(20))
    assert len({thread for _, thread in done}) <= workers


def test_a_few_items_a_worker_are_taken_ahead_not_all():
    taken = []

    def items():
        for item in range(100):
            taken.append(item)
            yield item

    results = ordered_map(lambda item: item, items(), workers=2, ahead=3)
    assert next(results) == 0
    assert len(taken) <= 2 * 3 + 1
    assert list(results) == list(range(1, 100))


def test_an_error_is_raised_where_its_item_comes():
    def fail_on_five(item: int) -> int:
        if item == 5:
            raise ValueError("five")
        return item

    results = ordered_map(fail_on_five, range(10), workers=2)
    assert [next(results) for _ in range(5)] == list(range(5))
    with pytest.raises(ValueError, match="five"):
        next(results)
