"""The contract every pipeline stage follows, written once.

A stage module holds its config (a frozen dataclass whose fields are part of the artifact
key), `key(conf, inputs, store)` (the key of its output artifact), `run(conf, inputs,
store, output_key, progress)` (reads its inputs, calls the core chunk by chunk, writes and
commits under `output_key`, and returns at once when that artifact is already committed) and
one line, `stage = Stage(...)`, that makes its Prefect task here. The key is computed once a
run, here: the task's cache key and the run it hands the key to share it (`Stage.execute`
outside a flow computes it and runs):

- the task's cache key is the output's artifact key, and only once that artifact is
  committed: until then it is unique to the task run, so Prefect never serves a result the
  store does not hold (a wiped store recomputes; a wiped PREFECT_HOME recomputes nothing,
  since each run() finds its artifact and returns);
- retries transient I/O errors only (the network, S3 throttling and 5xx answers,
  timeouts): a missing file, a full or read-only disk fails at once, as it would again,
  and bad data is quarantined with a reason, never retried;
- the result (small JSON: references and counts) is persisted.

A stage whose output lies outside the store (export: the files users open) is made with
`cached=False`: the store cannot tell whether those files are still there, so its task
always runs and its run finds, file by file, what is already written.

Inputs are named: artifact references, or the URI of data outside the store (a drop, a
synthetic drop's truth folder, the export's `out`). Every stage returns a `StageResult`, so a flow reads as a
list of stages, each taking the outputs of those before it by name.
"""

from __future__ import annotations

import dataclasses
import errno
import hashlib
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, get_type_hints

from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.context import TaskRunContext

from roverpipeline.schemas import ArtifactRef
from roverpipeline.storage import ArtifactStore, open_store
from roverpipeline.tasks.progress import report_progress

# errno values of failures that pass: the network, or a busy or interrupted call
_TRANSIENT_ERRNOS = frozenset(
    {
        errno.EAGAIN,
        errno.EINTR,
        errno.EBUSY,
        errno.ETIMEDOUT,
        errno.ECONNRESET,
        errno.ECONNREFUSED,
        errno.ECONNABORTED,
        errno.EPIPE,
        errno.ENETDOWN,
        errno.ENETUNREACH,
        errno.ENETRESET,
        errno.EHOSTDOWN,
        errno.EHOSTUNREACH,
    }
)
# pyarrow's S3 errors carry no errno: the AWS error name or HTTP status is in the message
_TRANSIENT_S3 = re.compile(
    r"AWS Error (NETWORK_CONNECTION|SLOW_DOWN|THROTTLING|SERVICE_UNAVAILABLE|INTERNAL_FAILURE"
    r"|REQUEST_TIMEOUT)\b|HTTP status (5\d\d|429)\b"
)
# botocore's answers from a busy or failing service
_TRANSIENT_S3_CODES = frozenset(
    {"SlowDown", "Throttling", "ThrottlingException", "RequestTimeout", "InternalError"}
)

Inputs = Mapping[str, "ArtifactRef | str | None"]
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class StageResult:
    """What a stage made: its artifacts by name, counts of its outcomes, and whether the
    artifacts were already committed (nothing was written)."""

    outputs: dict[str, ArtifactRef]
    counts: dict[str, int] = field(default_factory=dict)
    reused: bool = False

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON: what a Prefect task returns and persists."""
        return {
            "outputs": {name: ref.to_dict() for name, ref in self.outputs.items()},
            "counts": dict(self.counts),
            "reused": self.reused,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> StageResult:
        outputs = {name: ArtifactRef.from_dict(ref) for name, ref in data["outputs"].items()}
        return cls(outputs, dict(data["counts"]), bool(data["reused"]))


class StageRun(Protocol):
    def __call__(
        self,
        conf: Any,
        inputs: Inputs,
        store: ArtifactStore,
        output_key: str,
        progress: Progress | None = None,
    ) -> StageResult: ...


class StageKey(Protocol):
    def __call__(self, conf: Any, inputs: Inputs, store: ArtifactStore) -> str: ...


def config_from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """The config `dataclasses.asdict` gave, nested configs included (Prefect parameters are
    JSON, so configs cross into a task as dicts)."""
    hints = get_type_hints(cls)
    values = {}
    for item in dataclasses.fields(cls):
        if item.name not in data:
            continue
        value = data[item.name]
        kind = hints[item.name]
        if dataclasses.is_dataclass(kind) and isinstance(value, Mapping):
            value = config_from_dict(kind, value)
        values[item.name] = value
    unknown = set(data) - {item.name for item in dataclasses.fields(cls)}
    if unknown:
        raise TypeError(f"{cls.__name__} has no field(s) {', '.join(sorted(unknown))}")
    return cls(**values)


def _inputs_from_json(data: Mapping[str, Any]) -> dict[str, ArtifactRef | str | None]:
    return {
        name: ArtifactRef.from_dict(value) if isinstance(value, Mapping) else value
        for name, value in data.items()
    }


def _inputs_to_json(inputs: Inputs) -> dict[str, Any]:
    return {
        name: value.to_dict() if isinstance(value, ArtifactRef) else value
        for name, value in inputs.items()
    }


def committed_cache_key(artifact: str, key: str, store_uri: str) -> str:
    """The cache key of `artifact`'s `key` committed in `store_uri`."""
    return f"{artifact}-{hashlib.sha256(store_uri.encode()).hexdigest()[:16]}-{key}"


def _botocore_transient(err: BaseException) -> bool:
    """A botocore error of the connection, or a throttling or 5xx answer (botocore is not a
    dependency: its errors are told by their class names and response)."""
    if not type(err).__module__.startswith("botocore."):
        return False
    response = getattr(err, "response", None)
    if isinstance(response, Mapping):
        status = response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0)
        code = response.get("Error", {}).get("Code", "")
        return status >= 500 or status == 429 or code in _TRANSIENT_S3_CODES
    return any(kind.__name__ in ("ConnectionError", "HTTPClientError") for kind in type(err).mro())


def is_transient(err: BaseException) -> bool:
    """Whether `err` may pass if tried again: the network, a timeout, a busy service; not a
    missing file, a full or read-only disk, a refused permission or bad data."""
    if isinstance(err, OSError) and err.errno is not None:
        return err.errno in _TRANSIENT_ERRNOS
    if isinstance(err, (ConnectionError, TimeoutError)):
        return True
    if isinstance(err, OSError):
        return _TRANSIENT_S3.search(str(err)) is not None
    return _botocore_transient(err)


def failed_on_io(task, task_run, state) -> bool:
    """Prefect retry_condition_fn: True when the failure was transient I/O (`is_transient`)."""
    failure = state.result(raise_on_failure=False)
    return isinstance(failure, BaseException) and is_transient(failure)


class Stage:
    """One stage of a flow: its Prefect task, and the names of the inputs it takes."""

    def __init__(
        self,
        name: str,
        config: type,
        inputs: tuple[str, ...],
        run: StageRun,
        key: StageKey,
        *,
        artifact: str | None = None,
        cached: bool = True,
    ) -> None:
        self.name = name
        self.config = config
        self.inputs = inputs
        self.run = run
        self.key = key
        self.artifact = artifact = artifact or name
        self._keys: dict[str, str] = {}  # task run id -> its output key, from cache_key to body

        def cache_key(context, parameters: dict) -> str:
            conf = config_from_dict(config, parameters["conf"])
            store_uri = parameters["store_uri"]
            inputs = _inputs_from_json(parameters["inputs"])
            store = open_store(store_uri)
            output_key = key(conf, inputs, store)
            if store.exists(artifact, output_key):
                return committed_cache_key(artifact, output_key, store_uri)
            # not committed: the body runs, and takes the key from here
            self._keys[str(context.task_run.id)] = output_key
            return f"{artifact}-pending-{context.task_run.id}"

        def body(conf: dict, inputs: dict, store_uri: str) -> dict:
            # the key the cache policy computed for this task run, else (no cache policy)
            # computed here
            output_key = self._keys.pop(str(TaskRunContext.get().task_run.id), None)
            result = self.execute(
                config_from_dict(config, conf),
                _inputs_from_json(inputs),
                open_store(store_uri),
                report_progress(name),
                output_key=output_key,
            )
            return result.to_dict()

        body.__name__ = body.__qualname__ = name.replace("-", "_")
        body.__doc__ = run.__doc__
        caching = {"cache_key_fn": cache_key} if cached else {"cache_policy": NO_CACHE}
        self.task = task(
            name=name,
            **caching,
            persist_result=True,
            retries=2,
            retry_delay_seconds=[2, 10],
            retry_condition_fn=failed_on_io,
        )(body)

    def execute(
        self,
        conf: Any,
        inputs: Inputs,
        store: ArtifactStore,
        progress: Progress | None = None,
        *,
        output_key: str | None = None,
    ) -> StageResult:
        """Run the stage outside Prefect's task machinery (in a task's body, a Dask part, a
        test): its key computed once, unless given, and handed to its run."""
        if output_key is None:
            output_key = self.key(conf, inputs, store)
        return self.run(conf, inputs, store, output_key, progress)

    def __call__(self, conf: Any, available: Mapping[str, Any], store_uri: str) -> StageResult:
        """Run the task (in a flow) on the inputs it names, taken from `available`."""
        missing = [name for name in self.inputs if name not in available]
        if missing:
            raise KeyError(f"stage {self.name} needs {', '.join(missing)}, which no stage made")
        inputs = {name: available[name] for name in self.inputs}
        done = self.task(dataclasses.asdict(conf), _inputs_to_json(inputs), store_uri)
        return StageResult.from_dict(done)


def run_stages(
    stages: list[tuple[Stage, Any]], available: Mapping[str, Any], store_uri: str
) -> tuple[dict[str, Any], dict[str, int], list[StageResult]]:
    """Run `stages` in order, each on what the ones before made; returns every artifact by
    name (with the given inputs), the counts of all their outcomes, and each result."""
    made: dict[str, Any] = dict(available)
    counts: dict[str, int] = {}
    results = []
    for stage, conf in stages:
        result = stage(conf, made, store_uri)
        made.update(result.outputs)
        counts.update(result.counts)
        results.append(result)
    return made, counts, results
