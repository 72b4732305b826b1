"""Real servers for the cluster tests, each started in a temporary directory and stopped after:
a PostgreSQL cluster (Debian's `postgresql`: initdb, pg_ctl) and `make server` (`mlflow server`), both on
127.0.0.1 and a free port; `restartable_mlflow_server` is one that a test kills and starts again. Nothing is mocked;
a missing server binary skips its tests with a message that names it."""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

POSTGRES_BINARIES = ("initdb", "pg_ctl", "createdb")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def postgres_bindir() -> Path | str:
    """The folder holding initdb, pg_ctl and createdb (PATH, then Debian's
    /usr/lib/postgresql/<version>/bin, newest first), or the name of the first one missing."""
    found = shutil.which("initdb")
    folders = ([Path(found).resolve().parent] if found else []) + [
        Path(d) for d in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    for folder in folders:
        if all((folder / name).is_file() for name in POSTGRES_BINARIES):
            return folder
    for name in POSTGRES_BINARIES:
        if not any((folder / name).is_file() for folder in folders):
            return name
    return POSTGRES_BINARIES[0]


def _server_user() -> dict:
    """subprocess keywords that run the PostgreSQL server as an unprivileged user when we are
    root (postgres refuses to run as root): Debian's `postgres` user, else `nobody`."""
    if os.geteuid() != 0:
        return {}
    for name in ("postgres", "nobody"):
        with contextlib.suppress(KeyError):
            entry = pwd.getpwnam(name)
            return {"user": entry.pw_uid, "group": entry.pw_gid}
    pytest.skip("running as root without a 'postgres' or 'nobody' user to run PostgreSQL as")


@contextlib.contextmanager
def postgres_server(database: str = "optuna") -> Iterator[str]:
    """A PostgreSQL server in a temporary directory, on 127.0.0.1 only, trusting local TCP
    logins of user `mcgru`; yields the SQLAlchemy URL of database `database`; stopped and
    removed after."""
    with restartable_postgres_server(database) as server:
        yield server.url


class PostgresServer:
    """A running PostgreSQL cluster of `restartable_postgres_server`: its URL, and a crash
    (`kill`: SIGKILL of the postmaster) and a `start` again on the same data folder and port."""

    def __init__(self, bindir: Path, root: Path, database: str):
        self.bindir, self.root, self.data, self.log = bindir, root, root / "data", root / "server.log"
        self.port = free_port()
        self.url = f"postgresql+psycopg2://mcgru@127.0.0.1:{self.port}/{database}"
        self.as_user = _server_user()
        self.running = False

    def run(self, *command, check: bool = True) -> subprocess.CompletedProcess:
        result = subprocess.run([str(self.bindir / command[0]), *map(str, command[1:])], cwd=self.root,
                                capture_output=True, text=True, timeout=120, **self.as_user)
        if check and result.returncode != 0:
            raise RuntimeError(f"{command[0]} failed ({result.returncode}): {result.stderr}"
                               f"{self.log.read_text() if self.log.exists() else ''}")
        return result

    def start(self, within_s: float = 60) -> None:
        """Start the server (pg_ctl start), trying again for up to `within_s` s while the
        backends of a killed postmaster still hold its shared memory."""
        deadline = time.monotonic() + within_s
        while True:
            result = self.run("pg_ctl", "-D", self.data, "-l", self.log, "-w", "-t", "60", "-o",
                              f"-c listen_addresses=127.0.0.1 -c port={self.port} "
                              f"-c unix_socket_directories={self.root} -c fsync=off -c max_connections=100",
                              "start", check=time.monotonic() > deadline)
            if result.returncode == 0:
                self.running = True
                return
            time.sleep(0.5)

    def kill(self) -> int:
        """SIGKILL the postmaster (as a crash would: no shutdown, its clients' connections
        cut); returns its pid."""
        pid = int((self.data / "postmaster.pid").read_text().split()[0])
        os.kill(pid, signal.SIGKILL)
        self.running = False
        return pid

    def stop(self) -> None:
        self.run("pg_ctl", "-D", self.data, "-m", "fast", "-w", "-t", "60", "stop")
        self.running = False


@contextlib.contextmanager
def restartable_postgres_server(database: str = "optuna") -> Iterator[PostgresServer]:
    """`postgres_server` as a `PostgresServer` that a test may kill and start again."""
    bindir = postgres_bindir()
    if not isinstance(bindir, Path):
        pytest.skip(f"PostgreSQL server binary {bindir!r} not found (Debian: apt-get install -y "
                    "postgresql; .ci/run installs it)")
    root = Path(tempfile.mkdtemp(prefix="mcgru-postgres-"))
    server = PostgresServer(bindir, root, database)
    if server.as_user:
        os.chown(root, server.as_user["user"], server.as_user["group"])
    try:
        server.run("initdb", "-D", server.data, "-U", "mcgru", "--auth=trust", "-E", "UTF8", "--no-sync")
        server.start()
        server.run("createdb", "-h", "127.0.0.1", "-p", server.port, "-U", "mcgru", database)
        yield server
    finally:
        if server.running:
            server.stop()
        shutil.rmtree(root, ignore_errors=True)


REPOSITORY = Path(__file__).resolve().parents[1]


def make_command(target: str, **variables: str) -> str:
    """The shell command that `make TARGET` runs with these Makefile variables (``make -n``, the
    environment's stamp taken as up to date): the tests run what users run."""
    if shutil.which("make") is None:
        pytest.skip(f"'make' not found: the test runs `make {target}`")
    venv = Path(sys.executable).parent.parent
    result = subprocess.run(
        ["make", "-s", "-n", "-o", str(venv / ".installed"), target, f"VENV={venv}",
         *(f"{key}={value}" for key, value in variables.items())],
        cwd=REPOSITORY, capture_output=True, text=True, timeout=60, check=True)
    return result.stdout.strip()


def make_run(target: str, **variables: str) -> list[str]:
    """`make TARGET` with these Makefile variables, to run in any folder (the environment's stamp
    taken as up to date): the tests start the servers users start, make handing them the stores in
    their environment."""
    if shutil.which("make") is None:
        pytest.skip(f"'make' not found: the test runs `make {target}`")
    venv = Path(sys.executable).parent.parent
    return ["make", "-s", "-f", str(REPOSITORY / "Makefile"), "-o", str(venv / ".installed"), target,
            f"VENV={venv}", *(f"{key}={value}" for key, value in variables.items())]


def make_server_command(**variables: str) -> list[str]:
    """`make server` with these Makefile variables (`make_run`)."""
    return make_run("server", **variables)


def command_lines() -> dict[int, str]:
    """The command line of every process of this machine by pid, as `ps -eo pid,args` shows them
    to any user (its arguments joined by spaces)."""
    lines = {}
    for path in Path("/proc").glob("[0-9]*/cmdline"):
        with contextlib.suppress(OSError):
            lines[int(path.parent.name)] = path.read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    return {pid: line for pid, line in lines.items() if line}


def _mlflow_server_command(root: Path, port: int) -> tuple[list[str], str, dict]:
    """The command line, http URL and environment of `make server` over an SQLite backend and
    an artifact folder under `root`, on 127.0.0.1:`port`, one worker."""
    url = f"http://127.0.0.1:{port}"
    command = make_server_command(SERVER_STORE=f"sqlite:///{root}/mlflow.db",
                                  SERVER_ARTIFACTS=str(root / "artifacts"), SERVER_HOST="127.0.0.1",
                                  SERVER_PORT=str(port), SERVER_OPTS="--workers 1")
    # no GenAI job runner (its consumer processes): tracking needs none of it
    environment = {**os.environ, "MLFLOW_TRACKING_URI": "", "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    return command, url, environment


@contextlib.contextmanager
def mlflow_server(root: Path) -> Iterator[str]:
    """`make server` (`mlflow server`) over an SQLite backend and an artifact folder under
    `root`, on 127.0.0.1 and a free port, one worker; yields its http URL; stopped (SIGTERM,
    then SIGKILL) after."""
    root.mkdir(parents=True, exist_ok=True)
    command, url, environment = _mlflow_server_command(root, free_port())
    with serving(command, f"{url}/health", root / "server.log", "mlflow server",
                 cwd=root, env=environment, start_s=120):
        yield url


class RestartableMlflowServer:
    """`mlflow_server`'s server that a test kills (SIGKILL, no goodbye) and starts again on the
    same port, backend and artifact folder, as a crash and a restart would: `kill`, `start`,
    `restarts` (starts after the first), `url`."""

    def __init__(self, root: Path):
        root.mkdir(parents=True, exist_ok=True)
        self.root, self.restarts = root, -1
        self.command, self.url, self.environment = _mlflow_server_command(root, free_port())
        self.process: subprocess.Popen | None = None

    def start(self, *, wait: bool = True) -> None:
        """Start the server (its output appended to `server.log`); with ``wait``, until it answers."""
        with open(self.root / "server.log", "a") as log:
            self.process = subprocess.Popen(self.command, cwd=self.root, stdout=log, stderr=subprocess.STDOUT,
                                            start_new_session=True, env=self.environment)
        self.restarts += 1
        if wait:
            self.wait()

    def wait(self, start_s: float = 120) -> None:
        """Until the started server answers ``/health`` (RuntimeError with its log otherwise)."""
        _wait_ready(self.process, f"{self.url}/health", self.root / "server.log", "mlflow server", start_s)

    def kill(self) -> None:
        """SIGKILL the server's process group and reap it."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            _stop(self.process)


@contextlib.contextmanager
def restartable_mlflow_server(root: Path) -> Iterator[RestartableMlflowServer]:
    """A started `RestartableMlflowServer` over `root`, stopped after."""
    server = RestartableMlflowServer(root)
    try:
        server.start()
        yield server
    finally:
        server.stop()


def _wait_ready(server: subprocess.Popen, ready_url: str, log_path: Path, what: str, start_s: float) -> None:
    """Until ``ready_url`` answers 200, within ``start_s`` seconds (RuntimeError naming ``what``
    with its log otherwise, also when the server exits)."""
    deadline = time.monotonic() + start_s
    while True:
        with contextlib.suppress(OSError):
            with urllib.request.urlopen(ready_url, timeout=2) as response:
                if response.status == 200:
                    return
        if server.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{what} did not start: {log_path.read_text()}")
        time.sleep(0.5)


def _stop(server: subprocess.Popen) -> None:
    """Stop a server's process group: SIGTERM, then SIGKILL after 30 s."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(server.pid, signal.SIGTERM)
    try:
        server.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()


@contextlib.contextmanager
def serving(command: list[str], ready_url: str, log_path: Path, what: str, *, cwd: Path, env: dict,
            start_s: float) -> Iterator[None]:
    """Run a server ``command`` in a session of its own (its output in ``log_path``) until
    ``ready_url`` answers 200, within ``start_s`` seconds (RuntimeError naming ``what`` with its
    log otherwise); stop its process group after (SIGTERM, then SIGKILL after 30 s)."""
    log = open(log_path, "w")
    server = subprocess.Popen(command, cwd=cwd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                              env=env)
    try:
        _wait_ready(server, ready_url, log_path, what, start_s)
        yield
    finally:
        _stop(server)
        log.close()


@contextlib.contextmanager
def basic_auth_server(root: Path, admin_password: str) -> Iterator[str]:
    """`make server` with authentication (MLflow's basic-auth app: admin ``admin`` with
    ``admin_password``, given in $MLFLOW_AUTH_ADMIN_PASSWORD) over an SQLite backend and an
    artifact folder under `root`, on 127.0.0.1 and a free port, one worker; yields its http URL
    (no credentials in it); stopped (SIGTERM, then SIGKILL) after."""
    root.mkdir(parents=True, exist_ok=True)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    command = make_server_command(SERVER_STORE=f"sqlite:///{root}/mlflow.db",
                                  SERVER_ARTIFACTS=str(root / "artifacts"), SERVER_HOST="127.0.0.1",
                                  SERVER_PORT=str(port), SERVER_OPTS="--workers 1")
    environment = {**os.environ, "MLFLOW_TRACKING_URI": "", "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
                   "MLFLOW_AUTH_ADMIN_PASSWORD": admin_password}
    with serving(command, f"{url}/health", root / "server.log", "mlflow server (basic-auth)",
                 cwd=root, env=environment, start_s=120):
        yield url
