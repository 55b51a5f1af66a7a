"""The Prefect server of a `rover-vision` flow command, and what a failed run prints.

- A command killed with SIGKILL left Prefect's temporary server running (adopted by PID 1),
  and its flow run RUNNING in the database for good. Now the server dies with the command,
  and the next command marks the run Crashed, but never a run of a command still running.
- The command imported Prefect's server package itself (about 5 s here) only to start the
  server, and started it only once the flows were imported and the first run began.
- A flow run that failed printed Prefect's traceback of it before the command's one line.
- Commands started at once on one home (cron) migrated its new database together, and one
  of them died of it.

Commands run as subprocesses, as a user runs them, against real Prefect servers on one
temporary home, which the tests of this module share so that its database migrations
(10-20 s here) are paid once; the test of commands started at once has a new home of its own.
"""

from __future__ import annotations

import contextlib
import http.server
import json
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar

import psutil
import pytest
from cli_probe import MODULES_AT_EXIT

from roverpipeline.cli import prefect_server
from roverpipeline.synth.generate import SynthOptions

REPO = Path(__file__).resolve().parents[1]
COMMAND_S = 120  # a command on a fresh Prefect home took up to 25 s here, under load


@pytest.fixture(scope="module")
def drop(synth_drop) -> Path:
    return synth_drop(SynthOptions(sites=1, frames=2, seed=9, size=(128, 128))) / "nav"


@pytest.fixture(scope="module")
def home(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("prefect-home")


@pytest.fixture
def server(home: Path, monkeypatch) -> Iterator[str]:
    """A Prefect server on the shared home, started in the test process as a command starts
    its own; its API URL."""
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setenv("PREFECT_HOME", str(home))
    monkeypatch.setenv("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    api = prefect_server.ensure_server(home)
    assert api is not None and os.environ["PREFECT_API_URL"] == api
    try:
        yield api
    finally:
        prefect_server.stop_server()
    assert "PREFECT_API_URL" not in os.environ


def _env(home: Path, **extra: str) -> dict[str, str]:
    """The user's environment without Prefect settings: the command's defaults apply."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    return {**env, "PREFECT_HOME": str(home), **extra}


def _rover_vision(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "roverpipeline.cli.main", *args],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=COMMAND_S,
        check=False,
    )


def _flow_runs(home: Path) -> list[dict]:
    """The flow runs in the home's database, newest first (read-only: a server may be
    writing; a moment's lock is waited out)."""
    database = home / "prefect.db"
    if not database.exists():
        return []
    query = (
        "select flow_run.id, flow_run.state_type, flow_run.tags, flow_run_state.message "
        "from flow_run left join flow_run_state on flow_run_state.id = flow_run.state_id "
        "order by flow_run.created desc"
    )
    for _ in range(50):
        try:
            with contextlib.closing(
                sqlite3.connect(f"file:{database}?mode=ro", uri=True, timeout=5)
            ) as db:
                rows = db.execute(query).fetchall()
        except sqlite3.OperationalError:  # no tables yet, or locked
            time.sleep(0.1)
            continue
        return [{"id": i, "state": s, "tags": json.loads(t), "message": m} for i, s, t, m in rows]
    raise AssertionError(f"could not read {database}")


# the console script's main() with a progress listener that holds the flow run at its first
# report, until the command is killed: ARGV = HELD_FILE ARGS... (HELD_FILE: made once held)
HOLD = (
    "import sys, threading\n"
    "from pathlib import Path\n"
    "held = Path(sys.argv.pop(1))\n"
    "from roverpipeline.tasks.progress import add_listener\n"
    "def hold(stage, done, total):\n"
    "    held.touch()\n"
    "    threading.Event().wait()\n"
    "add_listener(hold)\n"
    "sys.argv = ['rover-vision', *sys.argv[1:]]\n"
    "from roverpipeline.cli.main import main\n"
    "main()\n"
)


@pytest.mark.slow
@pytest.mark.long
def test_sigkill_takes_the_server_along_and_the_next_command_marks_the_run_crashed(
    drop: Path, home: Path, tmp_path: Path
):
    """kill -9 of a nightly run: nothing of it is left running, and the next command marks
    its flow run Crashed (SIGKILL cannot be caught: no hook of the command runs). The run is
    held at its first stage's first progress report (HOLD) until the kill: a 2-pair nightly
    could otherwise end before the test saw it RUNNING."""
    env = _env(home)
    before = {run["id"] for run in _flow_runs(home)}
    held = tmp_path / "held"
    command = [sys.executable, "-c", HOLD, str(held), "nightly", str(drop), "--store"]
    log = tmp_path / "killed.log"
    with log.open("w") as sink:
        process = subprocess.Popen(
            [*command, str(tmp_path / "store")],
            cwd=REPO,
            env=env,
            stdout=sink,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # so that a failing test can still end its group
        )
    descendants: list[psutil.Process] = []
    try:
        # a command that never reaches its first stage is a hang, which pytest-timeout ends
        while not held.exists():
            assert process.poll() is None, f"the command ended:\n{log.read_text()}"
            time.sleep(0.1)
        # held in a stage: its flow run is RUNNING, and stays so until the kill
        new = [r for r in _flow_runs(home) if r["id"] not in before]
        assert [r["state"] for r in new] == ["RUNNING"], new
        (killed,) = new
        descendants = psutil.Process(process.pid).children(recursive=True)
        assert descendants, "no Prefect server process under the command"
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=10)
        _, alive = psutil.wait_procs(descendants, timeout=5)
        assert [p.pid for p in alive] == [], "the command's server outlived it"
        assert next(r for r in _flow_runs(home) if r["id"] == killed["id"])["state"] == "RUNNING"

        done = _rover_vision("nightly", str(drop), "--store", str(tmp_path / "store"), env=env)
        assert done.returncode == 0, done.stdout + done.stderr
        after = next(r for r in _flow_runs(home) if r["id"] == killed["id"])
        assert after["state"] == "CRASHED", after
        assert f"pid {process.pid}" in after["message"] and "killed" in after["message"]
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        for orphan in descendants:  # what the test found alive, when it failed
            with contextlib.suppress(psutil.Error):
                orphan.kill()


@pytest.mark.slow
@pytest.mark.long
def test_commands_started_at_once_all_run(drop: Path, tmp_path: Path):
    """Commands started at the same moment on one PREFECT_HOME (two nightly runs of one cron
    line) each start a server on its one database: their migrations of a new database
    collided (`index ... already exists`), a server died and its command exited 1 (2 of 4
    tries of two). Each server's start-up now waits for the others' (a lock in the home);
    all run, and their runs are in the home's one database, for the next command's sweep."""
    home = tmp_path / "prefect-home"  # a new database: all four migrate it at once
    env = _env(home)
    commands = 4
    logs = [tmp_path / f"command-{i}.log" for i in range(commands)]
    processes = []
    try:
        for i, log in enumerate(logs):
            with log.open("w") as sink:
                processes.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "roverpipeline.cli.main", "nightly", str(drop)]
                        + ["--store", str(tmp_path / f"store-{i}")],
                        cwd=REPO,
                        env=env,
                        stdout=sink,
                        stderr=subprocess.STDOUT,
                        start_new_session=True,  # so that a failing test can still end them
                    )
                )
        codes = [process.wait(timeout=COMMAND_S * commands) for process in processes]
        assert codes == [0] * commands, "\n".join(log.read_text() for log in logs)
    finally:
        for process in processes:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    runs = _flow_runs(home)
    assert [r["state"] for r in runs] == ["COMPLETED"] * commands, runs
    owners = {t for r in runs for t in r["tags"] if t.startswith(prefect_server.OWNER_PREFIX)}
    assert len(owners) == commands  # one run of each command
    assert list(home.glob(f"{prefect_server.LOG_PREFIX}*.log")) == []  # every server ended well


def _post(url: str, body: dict):
    return prefect_server.post_json(url, body, timeout=60)


class _BusyThenAnswering(http.server.BaseHTTPRequestHandler):
    """Answers 503, as Prefect's server does while its database is locked, `busy` times."""

    busy = 0
    asked: ClassVar[list[bytes]] = []

    def do_POST(self):
        type(self).asked.append(self.rfile.read(int(self.headers["Content-Length"])))
        busy = len(type(self).asked) <= type(self).busy
        self.send_response(503 if busy else 200)
        if busy:
            self.send_header("Retry-After", "0")
        self.send_header("Content-Type", "application/json")
        self.end_headers()
        self.wfile.write(b'{"exception_message": "Service Unavailable"}' if busy else b"[1]")

    def log_message(self, *args):
        pass


@pytest.mark.parametrize("busy", [0, 3, prefect_server.RETRIES + 1])
def test_a_busy_server_is_asked_again_as_prefects_client_does(busy: int):
    """Prefect's server answers 503 while its SQLite database is locked; its client asks
    again, and so must the sweep's requests: up to RETRIES times, then the error stands."""
    handler = type("Handler", (_BusyThenAnswering,), {"busy": busy, "asked": []})
    with http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler) as httpd:
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        url = f"http://127.0.0.1:{httpd.server_address[1]}/api/flow_runs/filter"
        try:
            if busy > prefect_server.RETRIES:
                with pytest.raises(OSError, match="503"):
                    prefect_server.post_json(url, {"limit": 1}, timeout=10)
                assert len(handler.asked) == prefect_server.RETRIES + 1
            else:
                assert prefect_server.post_json(url, {"limit": 1}, timeout=10) == [1]
                assert handler.asked == [b'{"limit": 1}'] * (busy + 1)
        finally:
            httpd.shutdown()


def _run_state(api: str, kind: str, run_id: str) -> dict:
    (run,) = _post(f"{api}/{kind}_runs/filter", {f"{kind}_runs": {"id": {"any_": [run_id]}}})
    return run["state"]


@pytest.mark.slow
@pytest.mark.long
def test_the_sweep_marks_only_runs_whose_command_is_gone(server: str):
    """A run is marked Crashed only where its command's process is gone from this host:
    ended, or its pid now another process's (another start time)."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    host = prefect_server.owner_tag().split(":")[1]
    owners = {
        "live": prefect_server.owner_tag(),  # this test's own process: a command running
        "dead": prefect_server.owner_tag(dead.pid),
        "reused": f"{prefect_server.OWNER_PREFIX}{host}:{os.getpid()}:1",
        "elsewhere": f"{prefect_server.OWNER_PREFIX}another-host:{dead.pid}:1",
    }
    flow = _post(f"{server}/flows/", {"name": "sweep-test"})
    runs = {
        name: _post(
            f"{server}/flow_runs/",
            {
                "flow_id": flow["id"],
                "name": name,
                "tags": [prefect_server.TAG, owner],
                "state": {"type": "RUNNING", "name": "Running"},
            },
        )["id"]
        for name, owner in owners.items()
    }
    task = _post(
        f"{server}/task_runs/",
        {
            "flow_run_id": runs["dead"],
            "task_key": "sweep-test",
            "dynamic_key": "0",
            "name": "stage",
            "state": {"type": "RUNNING", "name": "Running"},
        },
    )
    try:
        prefect_server.sweep_killed_runs(server)
        states = {name: _run_state(server, "flow", run_id) for name, run_id in runs.items()}
        assert {name: state["type"] for name, state in states.items()} == {
            "live": "RUNNING",
            "dead": "CRASHED",
            "reused": "CRASHED",
            "elsewhere": "RUNNING",
        }
        assert f"pid {dead.pid} on {host}" in states["dead"]["message"]
        assert _run_state(server, "task", task["id"])["type"] == "CRASHED"
    finally:
        for run_id in runs.values():  # leave nothing running for the other tests
            _post(
                f"{server}/flow_runs/{run_id}/set_state",
                {"state": {"type": "CANCELLED", "name": "Cancelled"}, "force": True},
            )


@pytest.mark.slow
@pytest.mark.long
def test_the_command_leaves_prefects_server_package_to_its_server(
    drop: Path, home: Path, tmp_path: Path
):
    """Prefect's client imports its server package (about 5 s here) to start the temporary
    server; the command starts the server itself."""
    modules = tmp_path / "modules.json"
    args = ["nightly", str(drop), "--store", str(tmp_path / "store")]
    done = subprocess.run(
        [sys.executable, "-c", MODULES_AT_EXIT, str(modules), *args],
        cwd=REPO,
        env=_env(home),
        capture_output=True,
        text=True,
        timeout=COMMAND_S,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    loaded = set(json.loads(modules.read_text()))
    assert "roverpipeline.flows.nightly" in loaded and "prefect.server.api.server" not in loaded


@pytest.mark.slow
@pytest.mark.long
def test_a_configured_api_starts_no_server(drop: Path, home: Path, server: str, tmp_path: Path):
    """With PREFECT_API_URL set, the command runs its flow there and starts nothing."""
    before = {run["id"] for run in _post(f"{server}/flow_runs/filter", {})}
    log = tmp_path / "command.log"
    with log.open("w") as sink:
        process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "roverpipeline.cli.main",
                "nightly",
                str(drop),
                "--store",
                str(tmp_path / "store"),
            ],
            cwd=REPO,
            env=_env(home, PREFECT_API_URL=server),
            stdout=sink,
            stderr=subprocess.STDOUT,
        )
    children: set[int] = set()
    with contextlib.suppress(psutil.Error):  # until it ends
        watched = psutil.Process(process.pid)
        while process.poll() is None:
            children |= {child.pid for child in watched.children(recursive=True)}
            time.sleep(0.05)
    assert process.wait(timeout=COMMAND_S) == 0, log.read_text()
    assert children == set(), "a server was started though PREFECT_API_URL was set"
    (run,) = [r for r in _post(f"{server}/flow_runs/filter", {}) if r["id"] not in before]
    assert run["state"]["type"] == "COMPLETED"
    assert prefect_server.TAG in run["tags"]
    assert any(tag.startswith(f"{prefect_server.OWNER_PREFIX}") for tag in run["tags"])


@pytest.mark.slow
@pytest.mark.long
def test_a_failed_flow_run_prints_one_line_and_debug_its_traceback(
    drop: Path, home: Path, tmp_path: Path
):
    """Prefect logs a failed flow or task run with its traceback (ERROR) whatever
    PREFECT_LOGGING_LEVEL says; the command's own line is all that should show."""
    model = tmp_path / "detector.onnx"
    model.write_text("not a model")  # passes the argument checks, fails the detect stage
    args = ["nightly", str(drop), "--store", str(tmp_path / "store"), "--detector", str(model)]
    failed = _rover_vision(*args, env=_env(home))
    output = failed.stdout + failed.stderr
    assert failed.returncode == 1, output
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("nightly run failed: ValueError: "), output
    assert "onnxruntime cannot load it" in lines[0]
    debug = _rover_vision("--debug", *args, env=_env(home))
    assert debug.returncode == 1
    assert "Traceback" in debug.stderr and "Encountered exception" in debug.stderr
