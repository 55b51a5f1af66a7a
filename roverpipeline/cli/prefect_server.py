"""Prefect's temporary server, run by rover-vision itself so that it dies with the command.

When no Prefect API is configured, Prefect 3 starts a temporary server (uvicorn) as a child
process when the first flow runs, and stops it from an `atexit` hook. A command killed with
SIGKILL runs no hook: the server was left running, adopted by PID 1 (about 200 MB), and the
flow run it was recording stayed RUNNING in the database for good. Prefect 3.9 offers no
option for either (`SubprocessASGIServer` has no parent-death hook), so a flow command starts
the same server itself (Prefect's app under uvicorn, with Prefect's settings for it), in
`ensure_server`, called from `cli.common.prefect_defaults`:

- the server process asks Linux to SIGKILL it when the command dies (prctl
  PR_SET_PDEATHSIG), and a watchdog thread ends it where that is missing;
- it is started before the flows are imported, so that its 5-10 s start-up overlaps theirs;
  the command listens on the port itself and hands the socket to the server, so that the
  flow's first request waits for the server in the socket's backlog: no polling, no port race;
- the command no longer imports Prefect's server package itself (about 5 s on this machine:
  Prefect's client imports it only to start the server), and a configured PREFECT_API_URL
  starts nothing;
- every flow run of the command is tagged with its host, pid and start time, and a command
  that starts a server marks Crashed the PENDING or RUNNING runs whose command is gone (their
  unfinished task runs too), never a run of a command still running.
- commands started at once (cron) share PREFECT_HOME's database, and each server's start-up
  (migrations, block registration) holds a lock on PREFECT_HOME/rover-vision-server.lock, so
  that no two run their migrations together (see `serve`).

Only the standard library is imported at the top: the server process starts by importing
this module, and `--help` imports cli.common.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

TAG = "rover-vision"  # on every flow run a rover-vision command starts
OWNER_PREFIX = "rover-vision-command:"  # then host:pid:start of the command
UNFINISHED = ("PENDING", "RUNNING")
LOG_PREFIX = "rover-vision-server-"  # PREFECT_HOME/rover-vision-server-<pid>.log
START_LOCK = "rover-vision-server.lock"  # PREFECT_HOME/rover-vision-server.lock
STOP_S = 10  # a server still there this long after SIGTERM gets SIGKILL
SWEEP_WAIT_S = 30  # how long a command's exit waits for its sweep to finish
PAGE = 200  # Prefect's default (and largest) page of runs

_state: dict = {}  # the server this process started: process, url, home, log, sweep
_tagged: list[contextlib.ExitStack] = []


def process_start(pid: int) -> str:
    """When `pid` started, in clock ticks since boot (Linux), so that a pid reused by a later
    process is not taken for the command that tagged a run; "" where it cannot be told."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return ""
    return stat.rsplit(")", 1)[1].split()[19]  # field 22, after the parenthesised name


def owner_tag(pid: int | None = None) -> str:
    """The tag naming the command whose flow runs carry it: host, pid and start time."""
    pid = os.getpid() if pid is None else pid
    return f"{OWNER_PREFIX}{socket.gethostname()}:{pid}:{process_start(pid)}"


def owner_gone(tag: str) -> bool:
    """Whether the command an owner tag names has ended. A command of another host, or a tag
    that is not one, is never taken for gone: its runs are not ours to judge."""
    host, _, rest = tag[len(OWNER_PREFIX) :].partition(":")
    pid_text, _, start = rest.partition(":")
    if not tag.startswith(OWNER_PREFIX) or host != socket.gethostname() or not pid_text.isdigit():
        return False
    pid = int(pid_text)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # another user's live process
        pass
    return bool(start) and process_start(pid) not in ("", start)  # the pid was reused


def tag_flow_runs() -> None:
    """Tag every flow run this process starts from now on with TAG and its owner tag (a
    Prefect tags context entered for the life of the process). Imports Prefect."""
    if _tagged:
        return
    import prefect

    stack = contextlib.ExitStack()
    stack.enter_context(prefect.tags(TAG, owner_tag()))
    _tagged.append(stack)


def configured_api_url() -> str | None:
    """The Prefect API the user configured, if any. The environment is read first; Prefect's
    settings (profiles, prefect.toml, .env) are asked, which costs its import (about 1.5 s),
    only where Prefect is imported already or one of those files could name an API."""
    if os.environ.get("PREFECT_API_URL"):
        return os.environ["PREFECT_API_URL"]
    if "prefect.context" not in sys.modules and not _settings_files_name_an_api():
        return None
    from prefect.settings import get_current_settings

    return get_current_settings().api.url or None


def _settings_files_name_an_api() -> bool:
    home = Path(os.environ.get("PREFECT_HOME", Path.home() / ".prefect")).expanduser()
    candidates = [
        (Path(os.environ.get("PREFECT_PROFILES_PATH", home / "profiles.toml")), "PREFECT_API_URL"),
        (Path("prefect.toml"), "url"),
        (Path("pyproject.toml"), "tool.prefect"),
        (Path(".env"), "PREFECT_API_URL"),
    ]
    for path, word in candidates:
        with contextlib.suppress(OSError, UnicodeDecodeError):
            if word in path.expanduser().read_text():
                return True
    return False


def run_own_server() -> None:
    """Let `cli.common.prefect_defaults` start the server (`cli.main.main` does, for the
    command's process). A command run in-process (typer's CliRunner, in tests) leaves it to
    Prefect, as before: there a patched flow may never run, and a server started for it
    would outlive the command in the test process."""
    _state["own"] = True


def owns_server() -> bool:
    return bool(_state.get("own"))


def ensure_server(home: Path, debug: bool = False) -> str | None:
    """Make sure flow runs of this process have a Prefect API: the configured one, else a
    temporary server started now (its URL in PREFECT_API_URL), stopped when the process
    exits, and gone with it if it is killed. Returns the URL of a server started here."""
    if sys.platform == "win32":  # no fd passing: Prefect starts its own, as before
        return None
    mine = _state.get("url")
    if mine:
        if (
            os.environ.get("PREFECT_API_URL") == mine
            and _state["home"] == home
            and _state["process"].poll() is None
        ):
            return mine  # a second flow command in this process
        # it ended, its home is not the one asked for, or PREFECT_API_URL names another
        stop_server()
        _refresh_prefect_settings()
    if configured_api_url():
        return None
    _start(home, debug)
    return _state["url"]


def _start(home: Path, debug: bool) -> None:
    home.mkdir(parents=True, exist_ok=True, mode=0o700)
    _remove_stale_logs(home)
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))  # a free port, chosen by the kernel: no race
    listener.listen(128)  # requests wait in the backlog until the server accepts them
    port = listener.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env["PREFECT_HOME"] = str(home)
    # what Prefect's SubprocessASGIServer sets for its temporary server
    env.update(PREFECT_UI_ENABLED="0", PREFECT__SERVER_EPHEMERAL="1", PREFECT__SERVER_FINAL="1")
    log_path = home / f"{LOG_PREFIX}{os.getpid()}.log"
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [*_python(), str(listener.fileno()), str(os.getpid())],
            pass_fds=(listener.fileno(),),
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=None if debug else log,  # its warnings are not the command's output
            # out of the command's process group: Ctrl-C or a group's SIGTERM reaches the
            # command, which records the flow run's end before it stops the server
            start_new_session=True,
        )
    listener.close()  # the server holds it now: if it dies, requests fail instead of waiting
    url = f"http://127.0.0.1:{port}/api"
    _state.update(process=process, url=url, home=home, log=log_path, stopping=False)
    os.environ["PREFECT_API_URL"] = url
    _refresh_prefect_settings()
    if not _state.get("registered"):
        # atexit runs hooks last-registered first: this one, registered before Prefect is
        # imported, runs after Prefect has sent its last events and logs
        atexit.register(stop_server)
        _state["registered"] = True
    threading.Thread(target=_watch, args=(process,), daemon=True).start()
    timeout = float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "90"))
    answered = threading.Event()
    sweep = threading.Thread(target=_sweep_quietly, args=(url, timeout, answered), daemon=True)
    sweep.start()
    _state.update(sweep=sweep, answered=answered)


def _python() -> list[str]:
    """The server's command line up to its arguments: this module's `serve`, found where this
    process found it, not in a package of the working folder (-P, Python 3.11+, leaves
    the working folder off sys.path too, so that it cannot shadow Prefect or uvicorn)."""
    root = str(Path(__file__).resolve().parents[2])
    boot = (
        f"import sys; sys.path.insert(0, {root!r}); from roverpipeline.cli.prefect_server import serve; "
        "serve(int(sys.argv[1]), int(sys.argv[2]))"
    )
    return [sys.executable, *(["-P"] if sys.version_info >= (3, 11) else []), "-c", boot]


def _remove_stale_logs(home: Path) -> None:
    """Logs of servers whose command was killed (a clean exit removes its own)."""
    for path in home.glob(f"{LOG_PREFIX}*.log"):
        pid = path.stem[len(LOG_PREFIX) :]
        if pid.isdigit() and owner_gone(f"{OWNER_PREFIX}{socket.gethostname()}:{pid}:"):
            path.unlink(missing_ok=True)


def _watch(process: subprocess.Popen) -> None:
    """Say on one line, with where its log is, if the server ends before the command."""
    code = process.wait()
    if _state.get("process") is process and not _state.get("stopping"):
        sys.stderr.write(
            f"rover-vision: Prefect's temporary server ended (status {code}); "
            f"its log: {_state['log']}\n"
        )


def stop_server() -> None:
    """Stop the server this process started (at exit): let the sweep of killed commands'
    runs finish once the server has answered it (a command that ended before its server
    was up leaves the sweep to the next one), then SIGTERM, and SIGKILL after STOP_S."""
    process = _state.get("process")
    if process is None:
        return
    _state["stopping"] = True
    answered = _state.get("answered")
    if answered is not None and answered.is_set() and process.poll() is None:
        _state["sweep"].join(SWEEP_WAIT_S)
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(STOP_S)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    if process.returncode in (0, -signal.SIGTERM):
        _state["log"].unlink(missing_ok=True)
    if os.environ.get("PREFECT_API_URL") == _state["url"]:
        del os.environ["PREFECT_API_URL"]
        _refresh_prefect_settings()
    _state.update(process=None, url=None, sweep=None)


def _refresh_prefect_settings() -> None:
    """Have Prefect read PREFECT_API_URL again, if it read its settings already (Prefect
    reads them when it is imported)."""
    if "prefect.context" in sys.modules:
        from prefect.context import refresh_global_settings_context

        refresh_global_settings_context()


# marking the runs of killed commands Crashed, through the server's REST API


RETRYABLE = (429, 502, 503)  # what Prefect's own client retries: 503 is a locked database
RETRIES = 5  # waits of 0.5, 1, 2, 4 and 8 s, as Prefect's client backs off


def post_json(url: str, body: dict, timeout: float):
    """POST `body` to Prefect's REST API and return the answer's JSON. The server answers
    503 while its SQLite database is locked by another writer (its own services, another
    command's runs): that answer, 429 and 502 are asked again after a wait, as Prefect's
    client does, honouring the server's Retry-After."""
    import urllib.error  # here: cli.main imports this module, and --help should be quick
    import urllib.request

    # the server is on 127.0.0.1: an http_proxy of the environment must not be asked for it
    opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    data = json.dumps(body).encode()

    def ask():
        request = urllib.request.Request(
            url, data=data, headers={"Content-Type": "application/json"}, method="POST"
        )
        with opener.open(request, timeout=timeout) as response:
            return json.loads(response.read() or b"null")

    for attempt in range(RETRIES):
        try:
            return ask()
        except urllib.error.HTTPError as error:
            if error.code not in RETRYABLE:
                raise
            time.sleep(_retry_after(error.headers.get("Retry-After"), 0.5 * 2**attempt))
    return ask()


def _retry_after(header: str | None, default: float) -> float:
    """Seconds the server asked to wait (Retry-After in seconds), else `default`."""
    try:
        return min(max(float(header), 0.0), 60.0) if header else default
    except ValueError:  # an HTTP date: rare from Prefect; the back-off will do
        return default


def _crashed(what: str) -> dict:
    return {
        "state": {"type": "CRASHED", "name": "Crashed", "message": what},
        "force": True,  # no orchestration rule may keep a run of a dead process running
    }


def sweep_killed_runs(
    api_url: str, timeout: float = 90, answered: threading.Event | None = None
) -> list[str]:
    """Mark Crashed each PENDING or RUNNING flow run tagged by a rover-vision command of
    this host that has ended (SIGKILL, a power cut: it could not say so itself), and the
    unfinished task runs of those runs; `answered` is set once the server has answered.
    Returns the ids of the flow runs marked."""
    marked: list[str] = []
    seen: set[str] = set()
    while True:
        runs = post_json(
            f"{api_url}/flow_runs/filter",
            {
                "flow_runs": {
                    "tags": {"all_": [TAG]},
                    "state": {"type": {"any_": list(UNFINISHED)}},
                },
                "limit": PAGE,
                "offset": len(seen) - len(marked),  # the unmarked ones come back each page
            },
            timeout,
        )
        if answered is not None:
            answered.set()
        for run in runs:
            seen.add(run["id"])
            owner = next((t for t in run["tags"] if t.startswith(OWNER_PREFIX)), None)
            if owner is None or not owner_gone(owner):
                continue
            host, pid = owner[len(OWNER_PREFIX) :].split(":")[:2]
            message = (
                f"The rover-vision command that ran it (pid {pid} on {host}) "
                "was killed before the run ended"
            )
            post_json(f"{api_url}/flow_runs/{run['id']}/set_state", _crashed(message), timeout)
            marked.append(run["id"])
        if len(runs) < PAGE:
            break
    while marked:
        tasks = post_json(
            f"{api_url}/task_runs/filter",
            {
                "task_runs": {
                    "flow_run_id": {"any_": marked},
                    "state": {"type": {"any_": list(UNFINISHED)}},
                },
                "limit": PAGE,
            },
            timeout,
        )
        for task_run in tasks:
            message = "The command of its flow run was killed before the run ended"
            post_json(f"{api_url}/task_runs/{task_run['id']}/set_state", _crashed(message), timeout)
        if len(tasks) < PAGE:
            break
    return marked


def _sweep_quietly(api_url: str, timeout: float, answered: threading.Event) -> None:
    """The sweep, in a thread of the command: its first request waits for the server to
    start. A failure leaves the runs for the next command; the flow run says the rest."""
    with contextlib.suppress(OSError, ValueError):  # URLError and HTTPError are OSErrors
        sweep_killed_runs(api_url, timeout, answered)


# the server process: _python() FD PARENT_PID


def _die_with(parent: int) -> None:
    """Be killed when the command dies, however it dies (SIGKILL included)."""
    if sys.platform.startswith("linux"):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # it died before prctl took effect
        os._exit(1)

    def watchdog() -> None:  # where prctl is missing
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watchdog, daemon=True).start()


def serve(fd: int, parent: int) -> None:
    """Run Prefect's server app on the listening socket `fd`, as Prefect's temporary server
    runs it (uvicorn, the app factory, lifespan on), until SIGTERM or `parent`'s death.

    Commands started at once (two nightly runs from one cron line) each start a server on
    PREFECT_HOME's one SQLite database, and Prefect runs its migrations in the app's start-up
    with only a thread lock around them: two servers migrating a new database together
    collide (`index ... already exists`) and one dies, and its command with it. A database of
    each command's own (PREFECT_API_DATABASE_CONNECTION_URL on a temporary file) would avoid
    that, but a command's runs would then be gone when it ends: the next command could no
    longer mark Crashed the runs of a killed one (sweep_killed_runs), and nothing would be
    left to look at. So the database stays shared, and each server holds an exclusive lock on
    PREFECT_HOME/START_LOCK (flock: the kernel lets go of it when the process dies, however)
    from just before its start-up (migrations, block registration, services) until it is
    done; Prefect's import and the app's creation, the slow part, overlap the others'. Once
    up, servers share the database as they did (SQLite's locks; 503s are asked again)."""
    _die_with(parent)
    import uvicorn

    listener = socket.socket(fileno=fd)  # the family is read from the socket: AF_INET
    config = uvicorn.Config(
        "prefect.server.api.server:create_app",
        factory=True,
        log_level="error",
        lifespan="on",
        timeout_graceful_shutdown=5,
    )
    config.load()  # imports Prefect's server and creates the app: no database yet
    home = Path(os.environ.get("PREFECT_HOME", Path.home() / ".prefect")).expanduser()
    lock = start_lock(home)  # waited for with SIGTERM's default: a stop ends the wait

    class Server(uvicorn.Server):
        async def startup(self, sockets=None) -> None:
            try:
                await super().startup(sockets=sockets)  # the app's lifespan start-up first
            finally:
                lock.close()  # started or failed, the next server may start

    Server(config).run(sockets=[listener])


def start_lock(home: Path):
    """Take the exclusive lock of a server's start-up on `home` (see `serve`), waiting while
    another server holds it; returns the open lock file, whose closing lets go of it."""
    import fcntl  # POSIX: no server of ours is started elsewhere (ensure_server)

    home.mkdir(parents=True, exist_ok=True, mode=0o700)
    lock = (home / START_LOCK).open("a")
    fcntl.flock(lock, fcntl.LOCK_EX)
    return lock
