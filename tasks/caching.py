"""The Prefect cache key of every task: its output's artifact key, once that is committed.

Until the artifact is in the store the key is unique to the task run, so Prefect never
serves a result the store does not hold (a wiped store recomputes; a wiped PREFECT_HOME
recomputes nothing, since each task's run() finds its artifact and returns).
"""

from __future__ import annotations

import hashlib

from storage import open_store


def committed_cache_key(context, stage: str, key: str, store_uri: str) -> str:
    """`stage`'s artifact `key` in `store_uri` if committed there, else a key of this run alone."""
    if open_store(store_uri).exists(stage, key):
        return f"{stage}-{hashlib.sha256(store_uri.encode()).hexdigest()[:16]}-{key}"
    return f"{stage}-pending-{context.task_run.id}"
