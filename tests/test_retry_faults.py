"""What a stage's task retries (tasks/_stage.py `failed_on_io`): transient I/O only, judged
on exceptions real failures raise; and a store write that fails names the file it was writing.
"""

from __future__ import annotations

import errno
import http.server
import resource
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import boto3
import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs
import pytest
from botocore.config import Config
from botocore.exceptions import BotoCoreError, ClientError
from prefect import flow

from roverpipeline.schemas import SchemaSpec, register
from roverpipeline.storage import open_store
from roverpipeline.storage.drops import open_drop
from roverpipeline.tasks._stage import Stage, StageResult, failed_on_io

ROWS = register(SchemaSpec("retry_test_rows", 1, pa.schema([("value", pa.int64())])))


@dataclass
class _State:
    """What failed_on_io reads of a Prefect state: the exception it holds."""

    value: object = field(default=None)

    def result(self, raise_on_failure: bool = False):
        return self.value


def _raised(action: Callable[[], object]) -> Exception:
    try:
        action()
    except (OSError, ValueError, BotoCoreError, ClientError) as err:
        return err
    raise AssertionError("expected the action to fail")


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class _S3Errors(http.server.BaseHTTPRequestHandler):
    """An S3 endpoint that answers every request with one error status and code."""

    status, code = 503, "SlowDown"

    def _reply(self) -> None:
        body = f"<Error><Code>{self.code}</Code><Message>test</Message></Error>".encode()
        self.send_response(self.status)
        self.send_header("Content-Type", "application/xml")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    do_GET = do_PUT = do_POST = do_HEAD = do_DELETE = _reply

    def log_message(self, *args: object) -> None:
        pass


@contextmanager
def _s3_answering(status: int, code: str) -> Iterator[str]:
    """host:port of an S3 endpoint failing every request with `status` and `code`."""
    handler = type("Handler", (_S3Errors,), {"status": status, "code": code})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield f"127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def _pyarrow_s3(endpoint: str) -> pafs.S3FileSystem:
    return pafs.S3FileSystem(
        endpoint_override=endpoint,
        scheme="http",
        access_key="testing",
        secret_key="testing",
        region="us-east-1",
        retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=1),
        connect_timeout=1,
        request_timeout=1,
    )


def _pyarrow_upload(endpoint: str) -> None:
    with _pyarrow_s3(endpoint).open_output_stream("bucket/key") as out:
        out.write(b"bytes")


def _boto_s3(endpoint: str):
    return boto3.client(
        "s3",
        endpoint_url=f"http://{endpoint}",
        region_name="us-east-1",
        aws_access_key_id="testing",
        aws_secret_access_key="testing",
        config=Config(retries={"total_max_attempts": 1}, connect_timeout=1, read_timeout=1),
    )


def _pyarrow_error(status: int, code: str) -> Exception:
    with _s3_answering(status, code) as endpoint:
        return _raised(lambda: _pyarrow_upload(endpoint))


def _pyarrow_lookup_error(status: int, code: str) -> Exception:
    """A HEAD's error, which has no body: pyarrow reports only its HTTP status."""
    with _s3_answering(status, code) as endpoint:
        return _raised(lambda: _pyarrow_s3(endpoint).get_file_info("bucket/key"))


def _boto_error(status: int, code: str) -> Exception:
    with _s3_answering(status, code) as endpoint:
        return _raised(lambda: _boto_s3(endpoint).put_object(Bucket="b", Key="k", Body=b"x"))


def _refused_connection() -> Exception:
    return _raised(lambda: socket.create_connection(("127.0.0.1", _closed_port()), timeout=1))


def _reset_connection() -> Exception:
    """A peer that closes with unread data sends RST: the next read is ECONNRESET."""
    with socket.create_server(("127.0.0.1", 0)) as server:
        client = socket.create_connection(server.getsockname(), timeout=1)
        peer, _ = server.accept()
        with client:
            client.sendall(b"unread")
            time.sleep(0.05)
            peer.close()
            return _raised(lambda: client.recv(1))


def _read_timeout() -> Exception:
    left, right = socket.socketpair()
    with left, right:
        left.settimeout(0.01)
        return _raised(lambda: left.recv(1))


def _would_block() -> Exception:
    left, right = socket.socketpair()
    with left, right:
        left.setblocking(False)
        return _raised(lambda: left.recv(1))


def _write_full_device() -> None:
    with open("/dev/full", "wb", buffering=0) as full:
        full.write(b"x" * 4096)


TRANSIENT = {
    "connection refused": _refused_connection,
    "connection reset": _reset_connection,
    "socket timeout": _read_timeout,
    "EAGAIN": _would_block,
    "pyarrow S3 unreachable": lambda: _raised(
        lambda: _pyarrow_upload(f"127.0.0.1:{_closed_port()}")
    ),
    "pyarrow S3 SlowDown": lambda: _pyarrow_error(503, "SlowDown"),
    "pyarrow S3 HTTP 503": lambda: _pyarrow_lookup_error(503, "ServiceUnavailable"),
    "pyarrow S3 InternalError": lambda: _pyarrow_error(500, "InternalError"),
    "pyarrow S3 RequestTimeout": lambda: _pyarrow_error(400, "RequestTimeout"),
    "boto S3 unreachable": lambda: _raised(
        lambda: _boto_s3(f"127.0.0.1:{_closed_port()}").list_buckets()
    ),
    "boto S3 SlowDown": lambda: _boto_error(503, "SlowDown"),
    "boto S3 InternalError": lambda: _boto_error(500, "InternalError"),
}


PERMANENT = {
    "ENOENT": lambda: _raised(Path("/nonexistent-drop/product.png").read_bytes),
    "ENOTDIR": lambda: _raised(Path(__file__, "product.png").read_bytes),
    "EISDIR": lambda: _raised(lambda: Path(__file__).parent.write_bytes(b"x")),
    "ENOSPC": lambda: _raised(_write_full_device),
    "EROFS": lambda: OSError(errno.EROFS, "Read-only file system"),
    "EACCES": lambda: PermissionError(errno.EACCES, "Permission denied"),
    "pyarrow missing file": lambda: _raised(
        lambda: pafs.LocalFileSystem().open_input_file("/nonexistent-drop/product.png")
    ),
    "missing drop": lambda: _raised(lambda: open_drop("/nonexistent-drop")),
    "missing store file": lambda: _raised(
        lambda: open_store("/nonexistent-store").read_file("quarantine/part-0.parquet")
    ),
    "pyarrow S3 AccessDenied": lambda: _pyarrow_error(403, "AccessDenied"),
    "pyarrow S3 NoSuchBucket": lambda: _pyarrow_error(404, "NoSuchBucket"),
    "pyarrow S3 HTTP 403": lambda: _pyarrow_lookup_error(403, "AccessDenied"),
    "boto S3 AccessDenied": lambda: _boto_error(403, "AccessDenied"),
    "bad label": lambda: ValueError("label: no Product_Observational"),
}


@pytest.mark.parametrize("name", TRANSIENT)
def test_transient_failures_are_retried(name):
    err = TRANSIENT[name]()
    assert failed_on_io(None, None, _State(err)), repr(err)


@pytest.mark.parametrize("name", PERMANENT)
def test_failures_that_would_repeat_are_not_retried(name):
    err = PERMANENT[name]()
    assert not failed_on_io(None, None, _State(err)), repr(err)


@contextmanager
def _file_size_limit(limit: int) -> Iterator[None]:
    """Writes past `limit` bytes fail with EFBIG, as the kernel enforces RLIMIT_FSIZE."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    ignored = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, ignored)


def _artifact_rows(rows: int) -> pa.Table:
    return pa.table({"value": np.random.default_rng(0).integers(0, 2**62, rows)})


def test_a_write_that_fails_midway_names_the_file_and_keeps_its_errno(tmp_path):
    store = open_store(str(tmp_path / "store"))
    writer = store.writer("demo", ROWS, stage_version=1, params={"n": 1})
    with _file_size_limit(4096), pytest.raises(OSError) as caught:
        writer.write(_artifact_rows(10_000))
    message = str(caught.value)
    assert caught.value.errno == errno.EFBIG, message
    assert f"{store.uri}/artifacts/demo/{writer.key}/data/part-" in message, message
    assert ".parquet: File too large" in message and "\n" not in message
    assert not failed_on_io(None, None, _State(caught.value))
    assert not list((tmp_path / "store").rglob("*.tmp"))  # the temporary is removed


def test_a_store_under_a_file_names_the_file_it_could_not_write(tmp_path):
    (tmp_path / "a-file").write_text("not a folder")
    store = open_store(str(tmp_path / "a-file" / "store"))
    writer = store.writer("demo", ROWS, stage_version=1, params={"n": 1})
    with pytest.raises(NotADirectoryError) as caught:
        writer.write(_artifact_rows(3))
    message = str(caught.value)
    assert f"{store.uri}/artifacts/demo/{writer.key}/data/part-" in message, message
    assert message.endswith(".parquet: Not a directory")
    assert not failed_on_io(None, None, _State(caught.value))


def test_an_s3_write_turned_away_names_the_file_and_is_still_retried():
    with _s3_answering(503, "SlowDown") as endpoint:
        store = open_store(
            "s3://bucket/store",
            endpoint_override=endpoint,
            scheme="http",
            access_key="testing",
            secret_key="testing",
            region="us-east-1",
            retry_strategy=pafs.AwsStandardS3RetryStrategy(max_attempts=1),
        )
        with pytest.raises(OSError) as caught:
            store.put_file("quarantine/part-0.parquet", _artifact_rows(3), ROWS)
    message = str(caught.value)
    assert message.startswith("s3://bucket/store/quarantine/part-0.parquet: "), message
    assert "SLOW_DOWN" in message and failed_on_io(None, None, _State(caught.value))


@dataclass(frozen=True)
class _NoConfig:
    """A stage config with no fields."""


def _failing_stage(name: str, failure: Exception, times: int, tries: list[int]) -> Stage:
    """A stage whose run raises `failure` on its first `times` tries, then succeeds."""

    def run(conf, inputs, store, output_key, progress=None) -> StageResult:
        tries.append(1)
        if len(tries) <= times:
            raise failure
        return StageResult({}, {"done": 1})

    return Stage(name, _NoConfig, (), run, lambda conf, inputs, store: "0" * 32)


def _run_in_flow(stage: Stage, store_uri: str) -> StageResult:
    @flow(name=f"{stage.name}-flow")
    def one_stage() -> StageResult:
        return stage(_NoConfig(), {}, store_uri)

    return one_stage()


@pytest.mark.slow
def test_a_stage_that_finds_the_disk_full_is_tried_once(prefect_server, tmp_path):
    tries: list[int] = []
    stage = _failing_stage("full-disk", PERMANENT["ENOSPC"](), 3, tries)
    with pytest.raises(OSError) as caught:
        _run_in_flow(stage, str(tmp_path / "store"))
    assert caught.value.errno == errno.ENOSPC and len(tries) == 1


@pytest.mark.slow
def test_a_stage_whose_connection_was_reset_is_tried_again(prefect_server, tmp_path):
    tries: list[int] = []
    stage = _failing_stage("reset-connection", TRANSIENT["connection reset"](), 1, tries)
    assert _run_in_flow(stage, str(tmp_path / "store")).counts == {"done": 1}
    assert len(tries) == 2
