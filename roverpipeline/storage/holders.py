"""Who holds a file of the store's coordination protocols (the lease's tickets, the writers'
claims, the sweeps' marks), and whether that holder can still be at work: a process of this
host that is gone is not, whatever its files' times say."""

from __future__ import annotations

import os
import re
import socket


def host() -> str:
    """This host's name as file names hold it: letters, digits and dots only."""
    return re.sub(r"[^A-Za-z0-9.]", "", socket.gethostname()) or "host"


def alive(pid: int) -> bool:
    """Whether the process `pid` of this host exists (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
