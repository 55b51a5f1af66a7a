"""A `rover-vision` command stopped by SIGTERM (a scheduler's stop, `kill`) leaves nothing behind:
its training worker and Prefect's temporary server go with it, its flow run is marked Crashed,
and it says why it stopped. With Python's default SIGTERM handling both were left running.
(SIGKILL: tests/test_cli_prefect_server.py.)"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from roverpipeline.synth.generate import SynthOptions

pytest.importorskip("ultralytics", reason="training needs the [train] extra")

REPO = Path(__file__).resolve().parents[1]


def _command_line(process: psutil.Process) -> str:
    try:
        return " ".join(process.cmdline())
    except psutil.Error:  # ended meanwhile
        return ""


def _wait_for_children(
    parent: psutil.Process, names: tuple[tuple[str, ...], ...], timeout: float
) -> list:
    """The children of `parent` once, for each group of `names`, one runs a command line
    with one of them in it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        children = parent.children(recursive=True)
        lines = [_command_line(child) for child in children]
        if all(any(name in line for name in group for line in lines) for group in names):
            return children
        time.sleep(0.5)
    raise AssertionError(f"{names} did not all start within {timeout} s")


def _flow_run_states(home: Path) -> list[tuple[str, list[str]]]:
    """The state and tags of each flow run in the Prefect database of `home`."""
    database = f"file:{home / 'prefect.db'}?mode=ro"
    with contextlib.closing(sqlite3.connect(database, uri=True, timeout=10)) as db:
        rows = db.execute("select state_type, tags from flow_run").fetchall()
    return [(state, json.loads(tags)) for state, tags in rows]


@pytest.mark.slow
@pytest.mark.long
def test_sigterm_stops_training_worker_and_prefect_server(synth_drop, tmp_path):
    drop = synth_drop(
        SynthOptions(
            sites=3, frames=1, seed=3, size=(128, 128), val_fraction=0.34, test_fraction=0.34
        )
    )
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PREFECT_HOME"] = str(tmp_path / "prefect")
    env["PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"] = "90"
    command = [sys.executable, "-m", "roverpipeline.cli.main", "train-detector"]
    command += ["--data", str(drop / "yolo" / "data.yaml")]
    command += ["--out", str(tmp_path / "run"), "--epochs", "200", "--imgsz", "64", "--batch", "2"]
    log = tmp_path / "stderr.log"
    with log.open("w") as sink:  # the child holds its own copy of the file
        process = subprocess.Popen(
            command,
            cwd=REPO,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=sink,
            start_new_session=True,  # so that a failing test can still end the whole group
        )
    try:
        # the server: cli.prefect_server, or uvicorn where Prefect starts its own
        servers = ("roverpipeline.cli.prefect_server", "uvicorn")
        children = _wait_for_children(
            psutil.Process(process.pid),
            (("roverpipeline.training.yolo_worker",), servers),
            timeout=180,
        )
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=90)
        stderr = log.read_text()
        assert process.returncode == 128 + signal.SIGTERM, stderr
        assert "stopped by SIGTERM" in stderr
        assert "Traceback" not in stderr  # the run's crash is Prefect's to record, not to print
        _, alive = psutil.wait_procs(children, timeout=30)
        assert [_command_line(child) for child in alive] == []
        # the flow run is marked crashed, not left running
        assert [state for state, _ in _flow_run_states(tmp_path / "prefect")] == ["CRASHED"]
    finally:
        try:  # whatever of the group is left, when the test failed
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait()
