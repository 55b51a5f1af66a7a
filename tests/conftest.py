"""Shared fixtures: a store on a local folder and one on a real S3 API (moto's server), and
a real Prefect server for the flow tests.

The S3 server runs once per session on a free local port; each test gets its own prefix
in one bucket, so tests never see each other's files.
"""

from __future__ import annotations

import socket
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import boto3
import pytest
from moto.server import ThreadedMotoServer

from storage import ArtifactStore, open_store

BUCKET = "rover-vision-test"
CREDENTIALS = {"access_key": "testing", "secret_key": "testing", "region": "us-east-1"}


@dataclass(frozen=True)
class S3Server:
    """Where the test S3 API listens, and the options that reach it."""

    host_port: str
    bucket: str = BUCKET

    @property
    def credentials(self) -> dict[str, str]:
        return dict(CREDENTIALS)

    @property
    def url(self) -> str:
        return f"http://{self.host_port}"

    @property
    def options(self) -> dict[str, Any]:
        return {"endpoint_override": self.host_port, "scheme": "http", **self.credentials}

    def uri(self) -> str:
        """A fresh, empty store location in the test bucket."""
        return f"s3://{self.bucket}/{uuid.uuid4().hex}"


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="session")
def s3_server() -> Iterator[S3Server]:
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    s3 = S3Server(f"127.0.0.1:{port}")
    boto3.client(
        "s3",
        endpoint_url=s3.url,
        region_name=CREDENTIALS["region"],
        aws_access_key_id=CREDENTIALS["access_key"],
        aws_secret_access_key=CREDENTIALS["secret_key"],
    ).create_bucket(Bucket=BUCKET)
    yield s3
    server.stop()


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> ArtifactStore:
    """The same tests on both backends; the S3 server starts only if an s3 case runs."""
    if request.param == "local":
        return open_store(str(tmp_path / "store"))
    s3: S3Server = request.getfixturevalue("s3_server")
    return open_store(s3.uri(), **s3.options)


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory):
    """A real Prefect server for the module's flow runs (Prefect's test harness), with its
    home in a temporary folder."""
    from prefect.testing.utilities import prefect_test_harness

    home = tmp_path_factory.mktemp("prefect-home")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PREFECT_HOME", str(home))
        patch.setenv("PREFECT_LOCAL_STORAGE_PATH", str(home / "results"))
        patch.setenv("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
        with prefect_test_harness(server_startup_timeout=90):
            yield
