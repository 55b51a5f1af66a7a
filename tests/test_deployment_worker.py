"""deployments.yaml as an operator runs it: a Prefect server, the work pool, `prefect deploy
--all`, and a process worker running each of the four deployments: the nightly one on a
synthetic drop into a store, the reconstruct-sites one on it after, writing each site's files
into a folder, then, at once, retrain-distances on that store and the week's drop (a network
of each variant written, registered and made current) and train-detector on a tiny YOLO set
(two epochs at 64 px, exported to ONNX and scored). The server, the pool and the nightly's
store are the module's, made once for its tests.

Everything is a subprocess on 127.0.0.1, as it is unattended. The server's scheduler service
is off, so the yaml's cron schedules are registered but cannot start a run during the tests.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import psutil
import pytest
import yaml

from roverpipeline.storage import ModelRegistry, open_store
from roverpipeline.synth.generate import SynthOptions, generate
from rovervision.fuse import cloud_from_ply_bytes
from rovervision.terrain import read_geotiff

CHECKOUT = Path(__file__).resolve().parents[1]
SPEC = yaml.safe_load((CHECKOUT / "deployments.yaml").read_text())
PREFECT = (sys.executable, "-m", "prefect")
STARTUP_S = 90  # a fresh database's migrations took 15-18 s here
COMMAND_S = 60
RUN_S = 240
TRAIN_S = 600  # both training runs at once, on 2 cores
TAG = "ROVER_VISION_TEST_RUN"  # an environment variable every process we start inherits
NIGHTLY_ARTIFACTS = {"products", "pairs", "enhanced", "detections", "matches", "objects"}
NIGHTLY_DROP = SynthOptions(sites=1, frames=2, seed=5, size=(256, 256))
# the nightly drop's two pairs fall in the train and test splits, the week's two in val (the
# drop tests/test_training_sets.py labels: synth_drop renders each once a session)
WEEK = SynthOptions(sites=1, frames=2, seed=21, size=(256, 256))
# tests/test_train_detector.py's set: a site a split
DETECTOR_SET = SynthOptions(
    sites=3, frames=1, seed=3, size=(128, 128), val_fraction=0.34, test_fraction=0.34
)


def _spec(name: str) -> dict:
    return next(d for d in SPEC["deployments"] if d["name"] == name)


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


@dataclass(frozen=True)
class Deployed:
    """The module's Prefect server with deployments.yaml deployed on it, and its work pool."""

    processes: Processes
    api: str
    pool: str
    folder: Path  # the logs, and each run's inputs and outputs
    deployments: dict[str, Any]  # by name, as the server holds them

    def trigger(self, name: str, deployment: str, *params: str) -> None:
        """`prefect deployment run` of `deployment` with `params` (`--param` options)."""
        self.processes.run(name, "deployment", "run", deployment, *params)

    def run_once(self, timeout: float = RUN_S) -> None:
        """A worker that takes the runs waiting on the pool, runs them and exits; it starts
        outside the checkout: the pull step must take each flow run into it."""
        command = ("worker", "start", "--pool", self.pool, "--run-once")
        self.processes.run("worker", *command, cwd=self.folder, timeout=timeout)

    def run_of(self, name: str) -> Any:
        """The one flow run of the deployment `name` (its subflows' runs have none), which
        must have completed."""
        from prefect.client.orchestration import SyncPrefectClient

        deployment = self.deployments[name]
        with SyncPrefectClient(self.api) as client:
            (run,) = [r for r in client.read_flow_runs() if r.deployment_id == deployment.id]
        log = _tail(self.folder / "worker.log")
        assert run.state_type.value == "COMPLETED", (name, run.state, log)
        return run

    def table_artifact(self, key: str, run) -> list[dict]:
        """The rows of the table artifact `key` that `run` (or a subflow of it) published."""
        from prefect.client.orchestration import SyncPrefectClient
        from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

        with SyncPrefectClient(self.api) as client:
            (artifact,) = client.read_artifacts(
                artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[key]))
            )
            made_by = client.read_flow_run(artifact.flow_run_id)
            parents = {made_by.id}
            if made_by.parent_task_run_id is not None:  # a subflow's: its parent's run
                parents.add(client.read_task_run(made_by.parent_task_run_id).flow_run_id)
        assert run.id in parents, (key, artifact.flow_run_id, run.id)
        return json.loads(artifact.data)


@pytest.fixture(scope="module")
def deployed(tmp_path_factory) -> Iterator[Deployed]:
    """A Prefect server in a fresh Prefect home, quiet and offline, the work pool, and
    `prefect deploy --all`; the nightly drop is rendered while the server starts. Whatever
    the module started is stopped at its end however it ends, and nothing may be left."""
    from prefect.client.orchestration import SyncPrefectClient

    folder = tmp_path_factory.mktemp("deployed")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(
        PREFECT_HOME=str(folder / "prefect-home"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_SERVER_SERVICES_SCHEDULER_ENABLED="false",
        PREFECT_SERVER_UI_ENABLED="false",
        PREFECT_SERVER_LOGGING_LEVEL="WARNING",
        ROVER_VISION_CHECKOUT=str(CHECKOUT),
    )
    processes = Processes(env, folder)
    try:
        port = _free_port()
        api = processes.env["PREFECT_API_URL"] = f"http://127.0.0.1:{port}/api"
        server = processes.start(
            "server", "server", "start", "--host", "127.0.0.1", "--port", str(port)
        )
        generate(folder / "drop", NIGHTLY_DROP)  # while it starts
        _wait_until_healthy(api, server, folder / "server.log")
        (pool,) = {d["work_pool"]["name"] for d in SPEC["deployments"]}
        processes.run("work-pool", "work-pool", "create", pool, "--type", "process")
        processes.run(
            "deploy", "--no-prompt", "deploy", "--all", "--prefect-file", "deployments.yaml"
        )
        with SyncPrefectClient(api) as client:
            deployments = {d.name: d for d in client.read_deployments()}
        yield Deployed(processes, api, pool, folder, deployments)
    finally:
        left = processes.stop()
    assert not left, left


@pytest.fixture(scope="module")
def nightly_store(deployed: Deployed) -> tuple[Path, Path]:
    """The nightly deployment run by a worker on the rendered drop into a store: (drop,
    store)."""
    drop, store = deployed.folder / "drop", deployed.folder / "store"
    deployed.trigger(
        "trigger", "nightly/nightly", "--param", f"drop={drop}", "--param", f"store={store}"
    )
    deployed.run_once()
    deployed.run_of("nightly")
    return drop, store


def _check_networks(deployed: Deployed, run, store: Path, out: Path, week: Path) -> None:
    """What the retrain-distances run left: the store's four pairs labelled into one set, and
    each variant's network written, registered for the rig and made current."""
    spec = _spec("retrain-distances")
    assert run.parameters == {
        **spec["parameters"],
        "drop": str(week),
        "store": str(store),
        "out": str(out),
    }
    built = deployed.table_artifact("training-sets", run)
    (rig_id,) = {row["rig"] for row in built}
    pairs = {row["split"]: row["pairs"] for row in built}
    assert pairs == {"train": 1, "val": 2, "test": 1}, built
    sets = open_store(str(store)).catalog("training_set").to_pylist()
    (training_set,) = [row["key"] for row in sets]
    registry = ModelRegistry(open_store(str(store)))
    for variant in spec["parameters"]["variants"]:
        onnx = (out / f"distance-{variant}.onnx").read_bytes()
        sha256 = hashlib.sha256(onnx).hexdigest()
        current = registry.current(rig_id, f"distance-{variant}")
        assert current is not None and current["sha256"] == sha256, (variant, current)
        assert registry.get(sha256, rig_id).onnx == onnx
        card = (out / f"distance-{variant}.md").read_text()
        assert f"training_set artifact {training_set}" in card and rig_id in card
        scores = json.loads((out / f"distance-{variant}.eval.json").read_text())
        assert scores["vs_cahv"]["n"] > 0, scores


def _check_detector(deployed: Deployed, run, data: Path, out: Path, conf: dict) -> None:
    """What the train-detector run left: an ONNX export of the size it was trained at, with
    the set's classes, scored on the set's test site."""
    import onnx

    assert run.parameters["data"] == str(data / "yolo" / "data.yaml")
    assert run.parameters["conf"] == conf and run.parameters["eval_coco"] is None
    trained = json.loads((out / "result.json").read_text())
    model = Path(trained["onnx"])
    assert model.is_relative_to(out), model
    metadata = {p.key: p.value for p in onnx.load(str(model)).metadata_props}
    assert ast.literal_eval(metadata["imgsz"]) == [64, 64]
    assert ast.literal_eval(metadata["names"]) == {0: "crater", 1: "rock", 2: "artifact"}
    args = yaml.safe_load((out / "run" / "args.yaml").read_text())
    assert (args["epochs"], args["imgsz"]) == (2, 64)
    scores = json.loads((out / "eval.json").read_text())
    assert set(scores) == {"synthetic_test_sites"}
    assert {"map50", "map50_95", "precision", "recall"} <= set(scores["synthetic_test_sites"])
    (row,) = deployed.table_artifact("detector-scores", run)
    assert row["test set"] == "synthetic_test_sites"
    assert row["map50"] == scores["synthetic_test_sites"]["map50"]


@pytest.mark.slow
@pytest.mark.long
def test_the_deployments_register_as_the_yaml_says(deployed: Deployed):
    assert set(deployed.deployments) == {d["name"] for d in SPEC["deployments"]}
    for spec in SPEC["deployments"]:
        deployment = deployed.deployments[spec["name"]]
        assert deployment.work_pool_name == deployed.pool
        assert deployment.entrypoint == spec["entrypoint"]
        assert deployment.parameters == spec["parameters"]
        assert [s.schedule.cron for s in deployment.schedules] == [
            s["cron"] for s in spec.get("schedules", [])
        ]
        # the pull step's {{ $ROVER_VISION_CHECKOUT }} is filled in when deploying
        assert deployment.pull_steps == [
            {"prefect.deployments.steps.set_working_directory": {"directory": str(CHECKOUT)}}
        ]


@pytest.mark.slow
@pytest.mark.long
def test_a_worker_runs_the_nightly_and_reconstruct_ones(deployed: Deployed, nightly_store):
    drop, store = nightly_store
    run = deployed.run_of("nightly")  # the one triggered; no schedule fired
    params = {"drop": str(drop), "store": str(store)}
    assert run.parameters == {**_spec("nightly")["parameters"], **params}
    outcomes = deployed.table_artifact("nightly-outcomes", run)
    counts = {row["outcome"]: row["count"] for row in outcomes}
    assert counts["products_new"] == 4 and counts["pairs"] == 2
    made = set(open_store(str(store)).catalog().column("schema_name").to_pylist())
    assert NIGHTLY_ARTIFACTS <= made, made

    # the week's sites of the same drop (the nightly's stages are found done), truth poses
    out = deployed.folder / "sites"
    sites = [f"{name}={value}" for name, value in params.items()]
    sites += [f"out={out}", "poses=truth", f"truth={drop / 'truth'}"]
    options = [part for value in sites for part in ("--param", value)]
    deployed.trigger("trigger-sites", "reconstruct/reconstruct-sites", *options)
    deployed.run_once()
    run = deployed.run_of("reconstruct-sites")
    assert run.parameters["out"] == str(out)
    [folder] = out.iterdir()  # the drop's one site
    _open_site_files(folder)


@pytest.mark.slow
@pytest.mark.long
def test_a_worker_runs_the_retrain_and_detector_ones_at_once(
    deployed: Deployed, nightly_store, synth_drop
):
    """The weekly retraining on the nightly's store and the week's drop, and a detector
    trained on a tiny set, both taken by one worker at once."""
    pytest.importorskip("torch", reason="training needs the [train] extra")
    pytest.importorskip("ultralytics", reason="training needs the [train] extra")
    pytest.importorskip("onnx")
    from roverpipeline.training.train_detector import DetectorTrainConfig

    _, store = nightly_store
    week, detector_set = synth_drop(WEEK), synth_drop(DETECTOR_SET)
    networks, detector = deployed.folder / "networks", deployed.folder / "detector"
    retrain = [f"drop={week}", f"store={store}", f"out={networks}"]
    conf = asdict(
        DetectorTrainConfig(imgsz=64, epochs=2, batch=2, threads=2, close_mosaic=0, patience=2)
    )
    tiny = [f"data={detector_set / 'yolo' / 'data.yaml'}", f"out={detector}"]
    tiny += [f"eval_synth={detector_set}", "eval_coco=null", f"conf={json.dumps(conf)}"]
    for name, deployment, values in (
        ("trigger-retrain", "retrain-distances/retrain-distances", retrain),
        ("trigger-detector", "train-detector/train-detector", tiny),
    ):
        deployed.trigger(name, deployment, *(p for v in values for p in ("--param", v)))
    deployed.run_once(timeout=TRAIN_S)
    retrained, trained = deployed.run_of("retrain-distances"), deployed.run_of("train-detector")
    _check_networks(deployed, retrained, store, networks, week)
    _check_detector(deployed, trained, detector_set, detector, conf)
