"""deployments.yaml as an operator runs it: a Prefect server, the work pool, `prefect deploy
--all`, a process worker, the nightly deployment run on a synthetic drop into a store, and the
reconstruct-sites deployment run on it after, writing each site's files into a folder.

Everything is a subprocess on 127.0.0.1, as it is unattended. The server's scheduler service
is off, so the yaml's cron schedules are registered but cannot start a run during the test.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
import yaml

from rovervision.fuse import cloud_from_ply_bytes
from rovervision.terrain import read_geotiff
from storage import open_store
from synth.generate import SynthOptions, generate

CHECKOUT = Path(__file__).resolve().parents[1]
SPEC = yaml.safe_load((CHECKOUT / "deployments.yaml").read_text())
PREFECT = (sys.executable, "-m", "prefect")
STARTUP_S = 90  # a fresh database's migrations took 15-18 s here
COMMAND_S = 60
RUN_S = 240
TAG = "ROVER_VISION_TEST_RUN"  # an environment variable every process we start inherits
NIGHTLY_ARTIFACTS = {"products", "pairs", "enhanced", "detections", "matches", "objects"}


def _tail(log: Path, chars: int = 4000) -> str:
    return log.read_text(errors="replace")[-chars:]


class Processes:
    """Subprocesses started each in its own session and tagged through their environment, so
    that teardown also finds what escaped its group (the worker starts each flow run in a new
    session) or outlived its parent."""

    def __init__(self, env: dict[str, str], logs: Path):
        self.tag = uuid.uuid4().hex
        self.env = {**env, TAG: self.tag}
        self.logs = logs
        self.started: list[subprocess.Popen] = []

    def start(self, name: str, *args: str, cwd: Path = CHECKOUT) -> subprocess.Popen:
        with (self.logs / f"{name}.log").open("wb") as log:
            process = subprocess.Popen(
                [*PREFECT, *args],
                cwd=cwd,
                env=self.env,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.started.append(process)
        return process

    def run(self, name: str, *args: str, cwd: Path = CHECKOUT, timeout: float = COMMAND_S) -> None:
        """Run one prefect command to its end; a failure shows its output."""
        process = self.start(name, *args, cwd=cwd)
        log = self.logs / f"{name}.log"
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(
                f"`prefect {' '.join(args)}` still running after {timeout} s:\n{_tail(log)}"
            )
        assert process.returncode == 0, f"`prefect {' '.join(args)}`:\n{_tail(log)}"

    def tagged(self) -> list[psutil.Process]:
        found = []
        for process in psutil.process_iter():
            with contextlib.suppress(psutil.Error):
                if process.environ().get(TAG) == self.tag:
                    found.append(process)
        return found

    def stop(self) -> list[psutil.Process]:
        """SIGTERM each group still led by its process, SIGKILL what is left after a grace
        period; the tagged processes that are still there."""
        for process in self.started:
            if process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGTERM)
        _, alive = psutil.wait_procs(self.tagged(), timeout=15)
        for process in alive:
            with contextlib.suppress(psutil.NoSuchProcess):
                process.kill()
        psutil.wait_procs(alive, timeout=5)
        for process in self.started:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=5)
        return self.tagged()


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    """The environment of a fresh Prefect home, quiet and offline; whatever the test started
    is stopped however it ends."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(
        PREFECT_HOME=str(tmp_path / "prefect-home"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_SERVER_SERVICES_SCHEDULER_ENABLED="false",
        PREFECT_SERVER_UI_ENABLED="false",
        PREFECT_SERVER_LOGGING_LEVEL="WARNING",
        ROVER_VISION_CHECKOUT=str(CHECKOUT),
    )
    started = Processes(env, tmp_path)
    try:
        yield started
    finally:
        started.stop()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _wait_until_healthy(api: str, server: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + STARTUP_S
    while time.monotonic() < deadline:
        assert server.poll() is None, f"the server exited ({server.returncode}):\n{_tail(log)}"
        with contextlib.suppress(OSError), urllib.request.urlopen(f"{api}/health", timeout=5):
            return
        time.sleep(0.25)
    pytest.fail(f"no answer from {api}/health within {STARTUP_S} s:\n{_tail(log)}")


def _run_once(processes: Processes, pool: str, tmp_path: Path) -> None:
    """A worker that takes the runs waiting on `pool`, runs them and exits; it starts outside
    the checkout: the pull step must take each flow run into it."""
    processes.run(
        "worker", "worker", "start", "--pool", pool, "--run-once", cwd=tmp_path, timeout=RUN_S
    )


def _open_site_files(folder: Path) -> None:
    """Each file the export wrote into a site's folder opens as what it is."""
    import cv2

    site = folder.name
    cloud = cloud_from_ply_bytes((folder / "cloud.ply").read_bytes())
    assert len(cloud) > 1000 and (folder / "mesh.ply").read_bytes().startswith(b"ply\n")
    layers, grid, _ = read_geotiff(folder / f"{site}-terrain.tif")
    assert "height_m" in layers and grid.tags["SITE_ID"] == site
    assert "traversability" in read_geotiff(folder / f"{site}-classes.tif")[0]
    for name in ("cloud-top", "cloud-rover", "dem", "dem-sigma", "hillshade", "ortho", "hazards"):
        assert cv2.imread(str(folder / f"{name}.png")) is not None, name
    checks = json.loads((folder / "checks.json").read_text())
    assert checks and {c["site_id"] for c in checks} == {site}


@pytest.mark.slow
def test_deployments_register_and_a_worker_runs_the_nightly_and_reconstruct_ones(
    processes: Processes, tmp_path: Path
):
    from prefect.client.orchestration import SyncPrefectClient
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    port = _free_port()
    api = processes.env["PREFECT_API_URL"] = f"http://127.0.0.1:{port}/api"
    server = processes.start(
        "server", "server", "start", "--host", "127.0.0.1", "--port", str(port)
    )
    drop, store, out = tmp_path / "drop", tmp_path / "store", tmp_path / "sites"
    generate(drop, SynthOptions(sites=1, frames=2, seed=5, size=(256, 256)))  # while it starts
    _wait_until_healthy(api, server, tmp_path / "server.log")

    (pool,) = {d["work_pool"]["name"] for d in SPEC["deployments"]}
    processes.run("work-pool", "work-pool", "create", pool, "--type", "process")
    processes.run("deploy", "--no-prompt", "deploy", "--all", "--prefect-file", "deployments.yaml")
    with SyncPrefectClient(api) as client:
        deployments = {d.name: d for d in client.read_deployments()}
    assert set(deployments) == {d["name"] for d in SPEC["deployments"]}
    for spec in SPEC["deployments"]:
        deployment = deployments[spec["name"]]
        assert deployment.work_pool_name == pool and deployment.entrypoint == spec["entrypoint"]
        assert deployment.parameters == spec["parameters"]
        assert [s.schedule.cron for s in deployment.schedules] == [
            s["cron"] for s in spec.get("schedules", [])
        ]
        # the pull step's {{ $ROVER_VISION_CHECKOUT }} is filled in when deploying
        assert deployment.pull_steps == [
            {"prefect.deployments.steps.set_working_directory": {"directory": str(CHECKOUT)}}
        ]

    params = ("--param", f"drop={drop}", "--param", f"store={store}")
    processes.run("trigger", "deployment", "run", "nightly/nightly", *params)
    _run_once(processes, pool, tmp_path)
    with SyncPrefectClient(api) as client:
        (run,) = client.read_flow_runs()  # the one triggered; no schedule fired
        (outcomes,) = client.read_artifacts(
            artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["nightly-outcomes"]))
        )
    assert run.state_type.value == "COMPLETED", (run.state, _tail(tmp_path / "worker.log"))
    assert run.deployment_id == deployments["nightly"].id
    nightly = next(d for d in SPEC["deployments"] if d["name"] == "nightly")
    assert run.parameters == {**nightly["parameters"], "drop": str(drop), "store": str(store)}
    counts = {row["outcome"]: row["count"] for row in json.loads(outcomes.data)}
    assert outcomes.flow_run_id == run.id and counts["products_new"] == 4 and counts["pairs"] == 2
    made = set(open_store(str(store)).catalog().column("schema_name").to_pylist())
    assert NIGHTLY_ARTIFACTS <= made, made

    # the week's sites of the same drop (the nightly's stages are found done), truth poses
    sites = (*params, "--param", f"out={out}", "--param", "poses=truth")
    sites += ("--param", f"truth={drop / 'truth'}")
    processes.run("trigger-sites", "deployment", "run", "reconstruct/reconstruct-sites", *sites)
    _run_once(processes, pool, tmp_path)
    with SyncPrefectClient(api) as client:
        (run,) = [r for r in client.read_flow_runs() if r.id != run.id]
    assert run.state_type.value == "COMPLETED", (run.state, _tail(tmp_path / "worker.log"))
    assert run.deployment_id == deployments["reconstruct-sites"].id
    assert run.parameters["out"] == str(out)
    [folder] = out.iterdir()  # the drop's one site
    _open_site_files(folder)

    left = processes.stop()
    assert not left, left
