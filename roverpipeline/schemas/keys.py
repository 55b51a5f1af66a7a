"""Deterministic artifact keys: the hash that makes every stage idempotent.

A key is the sha256 of one canonical JSON text (sorted object keys, no whitespace,
ASCII only, input keys in the order given), so the same stage, stage version, parameters
and inputs give the same key in any process on any Python version, and a change in any
of them gives another key. Only plain JSON values are accepted: anything whose JSON text
could depend on the library doing the encoding (numpy scalars, dates, NaN) is refused
rather than guessed at. A subclass of float (numpy.float64 is one) is a float: the encoder
writes it as the float it is, so it keys as that float does.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

KEY_LENGTH = 32
_CANONICAL: dict[str, Any] = {
    "sort_keys": True,
    "separators": (",", ":"),
    "ensure_ascii": True,
    "allow_nan": False,
}


def _check_jsonable(value: Any, where: str, within: tuple[int, ...] = ()) -> None:
    """TypeError naming `where` unless `value` is plain JSON; `within` holds the ids of the
    containers above it, so a value that contains itself is refused, not recursed into."""
    if value is None or isinstance(value, (bool, int, str)):
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise TypeError(f"{where} is {value!r}; JSON has no NaN or infinity")
        return
    if isinstance(value, (list, tuple, Mapping)):
        if id(value) in within:
            raise TypeError(f"{where} contains itself; JSON has no cycles")
        within = (*within, id(value))
    if isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            _check_jsonable(item, f"{where}[{index}]", within)
        return
    if isinstance(value, Mapping):
        for name, item in value.items():
            if not isinstance(name, str):
                raise TypeError(
                    f"{where} has key {name!r} of type {type(name).__name__}; "
                    "JSON object keys must be str"
                )
            _check_jsonable(item, f"{where}[{name!r}]", within)
        return
    raise TypeError(
        f"{where} is a {type(value).__module__}.{type(value).__qualname__}, which is not "
        "JSON-able; convert it to None, bool, int, float, str, list or dict"
    )


def canonical_json(value: Any, name: str = "value") -> str:
    """The one JSON text of `value`: sorted keys, no whitespace, ASCII; TypeError if not JSON."""
    _check_jsonable(value, name)
    return json.dumps(value, **_CANONICAL)


def artifact_key(
    stage: str, stage_version: int, params: Mapping[str, Any], input_keys: Sequence[str]
) -> str:
    """The key of the artifact that `stage` at `stage_version` makes from these inputs."""
    if not isinstance(stage, str) or not stage:
        raise TypeError(f"stage must be a non-empty str, got {stage!r}")
    if isinstance(stage_version, bool) or not isinstance(stage_version, int):
        raise TypeError(f"stage_version must be an int, got {stage_version!r}")
    if not isinstance(params, Mapping):
        raise TypeError(f"params must be a mapping, got {type(params).__name__}")
    if isinstance(input_keys, str) or not all(isinstance(k, str) for k in input_keys):
        raise TypeError(f"input_keys must be a sequence of str, got {input_keys!r}")
    _check_jsonable(dict(params), "params")
    text = json.dumps(
        {
            "stage": stage,
            "stage_version": stage_version,
            "params": dict(params),
            "inputs": list(input_keys),
        },
        **_CANONICAL,
    )
    return hashlib.sha256(text.encode("ascii")).hexdigest()[:KEY_LENGTH]
