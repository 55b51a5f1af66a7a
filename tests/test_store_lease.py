"""The store lease: one holder at a time across processes, on a folder and on S3, and a
holder that died without letting go does not block the next one."""

from __future__ import annotations

import multiprocessing
import os
import time

import pytest

from roverpipeline.storage import lease, open_store


def _hold_and_log(uri: str, options: dict, log: str, barrier) -> None:
    store = open_store(uri, **options)
    barrier.wait()
    with lease.hold(store, "work", poll_s=0.02):
        with open(log, "a") as out:
            out.write(f"in {os.getpid()}\n")
        time.sleep(0.3)
        with open(log, "a") as out:
            out.write(f"out {os.getpid()}\n")


def _run_holders(uri: str, options: dict, log, holders: int = 3) -> list[str]:
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(holders)
    processes = [
        context.Process(target=_hold_and_log, args=(uri, options, str(log), barrier))
        for _ in range(holders)
    ]
    for process in processes:
        process.start()
    for process in processes:
        process.join(60)
        assert process.exitcode == 0
    return log.read_text().split()


def _assert_one_at_a_time(words: list[str], holders: int) -> None:
    events = list(zip(words[::2], words[1::2]))
    assert len(events) == 2 * holders
    for entered, left in zip(events[::2], events[1::2]):
        assert entered[0] == "in" and left[0] == "out"
        assert entered[1] == left[1]  # nobody came in before the holder went out


def test_holders_take_turns_on_a_folder(tmp_path):
    words = _run_holders(str(tmp_path / "store"), {}, tmp_path / "log")
    _assert_one_at_a_time(words, 3)
    assert not list((tmp_path / "store" / lease.LEASES / "work").rglob("*~*"))


def test_holders_take_turns_on_s3(s3_server, tmp_path):
    words = _run_holders(s3_server.uri(), s3_server.options, tmp_path / "log")
    _assert_one_at_a_time(words, 3)


class _Clock:
    """The lease's clock (its `time` module), run by the test: `sleep` moves it on at once and
    is counted, so that how long a holder waited is told whatever the machine's speed. A
    holder still waiting after `limit` seconds of it fails instead of spinning."""

    def __init__(self, now: float, limit: float = 60.0) -> None:
        self.now = now
        self.limit = limit
        self.slept: list[float] = []

    def time(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds
        if sum(self.slept) > self.limit:
            raise AssertionError(f"still waiting for the lease after {self.limit} s")


@pytest.fixture
def clock(monkeypatch) -> _Clock:
    clock = _Clock(time.time())
    monkeypatch.setattr(lease, "time", clock)
    return clock


def test_a_dead_holders_ticket_does_not_block(tmp_path, clock):
    store = open_store(str(tmp_path / "store"))
    dead = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(0,))
    dead.start()
    dead.join()
    tickets = tmp_path / "store" / lease.LEASES / "work" / "tickets"
    tickets.mkdir(parents=True)
    ticket = tickets / f"{1:012d}~{lease._host()}~{dead.pid}~deadbeef"
    ticket.write_bytes(b"")
    with lease.hold(store, "work"):
        assert not ticket.exists()  # found stale and removed
    assert clock.slept == []  # taken at the first look: no wait for the dead holder


def test_another_hosts_ticket_blocks_until_stale(tmp_path, clock):
    store = open_store(str(tmp_path / "store"))
    tickets = tmp_path / "store" / lease.LEASES / "work" / "tickets"
    tickets.mkdir(parents=True)
    ticket = tickets / f"{1:012d}~elsewhere~{os.getpid()}~cafe"
    ticket.write_bytes(b"")
    written = clock.now = 1_000_000.0  # its holder's last write, by the lease's clock
    os.utime(ticket, (written, written))
    with lease.hold(store, "work", stale_s=1.0, poll_s=0.05):
        waited = clock.now - written
        assert not ticket.exists()  # stale once not rewritten for stale_s, and removed
    # blocked until the ticket was stale, then taken at the next look
    assert 1.0 < waited <= 1.0 + 0.05 + 1e-6, waited
    assert set(clock.slept) == {0.05}


def test_the_lease_is_let_go_when_the_body_fails(tmp_path, clock):
    store = open_store(str(tmp_path / "store"))
    with pytest.raises(RuntimeError), lease.hold(store, "work"):
        raise RuntimeError("the body failed")
    tickets = tmp_path / "store" / lease.LEASES / "work" / "tickets"
    assert list(tickets.iterdir()) == []  # its ticket is gone
    with lease.hold(store, "work"):
        pass
    assert clock.slept == []  # the next holder did not wait
