"""The training process's network guard: remote hosts are refused and recorded, loopback and
local (Unix) sockets are not."""

from __future__ import annotations

import pytest

from roverpipeline.training import yolo_worker


def test_remote_hosts_are_refused_and_recorded():
    with pytest.raises(OSError, match="8.8.8.8"):
        yolo_worker._deny_network("socket.connect", (None, ("8.8.8.8", 53)))
    with pytest.raises(OSError, match="github.com"):
        yolo_worker._deny_network("socket.getaddrinfo", (b"github.com", 443, 0, 0, 0, 0))
    assert yolo_worker._attempts[-2:] == ["socket.connect 8.8.8.8", "socket.getaddrinfo github.com"]


def test_loopback_and_unix_sockets_pass():
    before = list(yolo_worker._attempts)
    yolo_worker._deny_network("socket.connect", (None, ("127.0.0.1", 4200)))
    yolo_worker._deny_network("socket.getaddrinfo", ("localhost", 4200, 0, 0, 0, 0))
    yolo_worker._deny_network("socket.connect", (None, "prefect.sock"))  # a Unix socket
    yolo_worker._deny_network("open", ("a.txt", "r", 0))
    assert yolo_worker._attempts == before
