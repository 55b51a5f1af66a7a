"""Shared fixtures: a store on a local folder and one on a real S3 API (moto's server), a
real Prefect server for the flow tests, and rendered synthetic drops.

The S3 server runs once per session on a free local port; each test gets its own prefix
in one bucket, so tests never see each other's files. The Prefect server also runs once per
session, and a drop is rendered once per session for each set of options asked for: each
caller gets a copy of its own.
"""

from __future__ import annotations

import contextlib
import inspect
import shutil
import socket
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import boto3
import pytest
from moto.server import ThreadedMotoServer

from roverpipeline.storage import ArtifactStore, open_store

if TYPE_CHECKING:
    from roverpipeline.synth.generate import SynthOptions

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

    def client(self) -> Any:
        """A boto3 S3 client on this server, to put or look at objects directly."""
        return boto3.client(
            "s3",
            endpoint_url=self.url,
            region_name=CREDENTIALS["region"],
            aws_access_key_id=CREDENTIALS["access_key"],
            aws_secret_access_key=CREDENTIALS["secret_key"],
        )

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
    s3.client().create_bucket(Bucket=BUCKET)
    yield s3
    server.stop()


@pytest.fixture(params=["local", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> ArtifactStore:
    """The same tests on both backends; the S3 server starts only if an s3 case runs."""
    if request.param == "local":
        return open_store(str(tmp_path / "store"))
    s3: S3Server = request.getfixturevalue("s3_server")
    return open_store(s3.uri(), **s3.options)


class PrefectApi:
    """The session's Prefect server: `with api.active():` runs the flows inside against it."""

    def __init__(self, home: Path):
        from prefect.server.api.server import SubprocessASGIServer
        from prefect.settings import PREFECT_SERVER_DATABASE_CONNECTION_URL, temporary_settings

        self.env = {
            "PREFECT_HOME": str(home),
            "PREFECT_LOCAL_STORAGE_PATH": str(home / "results"),
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        }
        database = f"sqlite+aiosqlite:///{home / 'prefect.db'}"
        self.server = SubprocessASGIServer(port=_free_port())
        with pytest.MonkeyPatch.context() as patch:  # started as Prefect's test harness does
            for name, value in self.env.items():
                patch.setenv(name, value)
            with temporary_settings(updates={PREFECT_SERVER_DATABASE_CONNECTION_URL: database}):
                self.server.start(timeout=90)

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        """What the harness sets around its flows; the log and event workers are drained at
        the end, so that nothing of one test reaches the server during another."""
        from prefect.context import _temporary_global_settings_context, get_settings_context
        from prefect.server.api.server import SubprocessASGIServer
        from prefect.settings import PREFECT_API_URL, temporary_settings

        prior = SubprocessASGIServer._instances.get(None)
        SubprocessASGIServer._instances[None] = self.server  # no second server in a flow run
        try:
            with pytest.MonkeyPatch.context() as patch:
                for name, value in self.env.items():
                    patch.setenv(name, value)
                with (
                    temporary_settings(updates={PREFECT_API_URL: self.server.api_url}),
                    _temporary_global_settings_context(get_settings_context()),
                ):
                    try:
                        yield
                    finally:
                        _drain_prefect_workers()
        finally:
            if prior is None:
                SubprocessASGIServer._instances.pop(None, None)
            else:
                SubprocessASGIServer._instances[None] = prior


def _drain_prefect_workers() -> None:
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker
    from prefect.utilities.asyncutils import run_coro_as_sync

    async def drain() -> None:
        with contextlib.suppress(RuntimeError):  # the log worker never started
            result = APILogWorker.instance().drain()
            if inspect.isawaitable(result):
                await result
        result = EventsWorker.drain_all()
        if inspect.isawaitable(result):
            await result

    run_coro_as_sync(drain())


@pytest.fixture(scope="session")
def prefect_api(tmp_path_factory) -> Iterator[PrefectApi]:
    """One real Prefect server for every flow test, with its home in a temporary folder: a
    start and its database migrations take 15-25 s here, paid once instead of once a module."""
    api = PrefectApi(tmp_path_factory.mktemp("prefect-home"))
    try:
        yield api
    finally:
        api.server.stop()


@pytest.fixture
def prefect_server(prefect_api: PrefectApi) -> Iterator[None]:
    """The session's Prefect server for the test's flow runs."""
    with prefect_api.active():
        yield


@pytest.fixture(scope="session")
def synth_drop(tmp_path_factory) -> Callable[[SynthOptions], Path]:
    """`synth_drop(options)`: a copy of its own of the drop rendered with `options`. Each set
    of options is rendered once a session (5-60 s here), however many modules ask for it; a
    copy takes a fraction of a second."""
    from roverpipeline.synth.generate import generate

    rendered: dict[SynthOptions, Path] = {}

    def drop(options: SynthOptions) -> Path:
        if options not in rendered:
            root = tmp_path_factory.mktemp("rendered")
            generate(root, options)
            rendered[options] = root
        copy = tmp_path_factory.mktemp("drop")
        shutil.copytree(rendered[options], copy, dirs_exist_ok=True)
        return copy

    return drop


@pytest.fixture(scope="session")
def site_before_placement(synth_drop, tmp_path_factory) -> tuple[Path, ArtifactStore, dict]:
    """The rendered site of the reconstruction tests (1 site, 3 supersampled 512 px pairs) and
    a store holding the stages before placement, run once a session: (drop, store, made).
    Tests add their own placements to the store; what is there they only read."""
    from roverpipeline.flows.stages import OBJECTS, shared_stages
    from roverpipeline.synth.generate import SynthOptions
    from roverpipeline.tasks import depth

    # supersampled, as a camera's optics blur: one ray a pixel aliases the regolith texture
    # differently in every view, and SfM finds too few matches between frames
    drop = synth_drop(SynthOptions(sites=1, frames=3, seed=41, size=(512, 512), supersample=True))
    store = open_store(str(tmp_path_factory.mktemp("site-store")))
    made = {"drop": str(drop), "truth": str(drop / "truth")}
    for stage, conf in [*shared_stages(OBJECTS), (depth.stage, depth.DepthConfig())]:
        made |= stage.execute(conf, made, store).outputs
    return drop, store, made
