"""`mcgru server` (`make server`): the shared MLflow tracking server, open only on a loopback address.

It runs ``mlflow server`` over a backend store and an artifact folder, both handed over in its
environment (``$MLFLOW_BACKEND_STORE_URI``, ``$MLFLOW_ARTIFACTS_DESTINATION``, which MLflow's
command line reads), never its arguments: ``ps`` shows those to every user, a database password
included. The rest of its options are passed on, but for those that would move it past mcgru's
checks (`refused_option`: another address or app, a credential on the command line). A server
that listens beyond this machine (any host but 127.0.0.1, ::1, localhost) authenticates every
request: MLflow's basic-auth app (``--app-name basic-auth``, the ``mlflow[auth]`` extra) answers
401 to any request without a valid user and password, reads included, and lets users other than
the admin and an experiment's creator only read it (`DEFAULT_PERMISSION`). It refuses to start
such a server without authentication unless told to serve it open (``--open``, ``make server
SERVER_OPEN=1``).

The admin user is created at the first start: its name from ``$MLFLOW_AUTH_ADMIN_USERNAME``
(default ``admin``), its password from ``$MLFLOW_AUTH_ADMIN_PASSWORD`` or a password file
(``--password-file``, ``SERVER_PASSWORD_FILE=``; at least `MIN_PASSWORD_LENGTH` characters,
MLflow's rule). Later starts over the same auth folder find the users there and stay
authenticated without a password, on any host. The auth folder is the SQLite backend store's
folder (else the home's store folder, `mcgru.platform.home`); it holds `AUTH_CONFIG` (MLflow's
settings, mode 0600: the admin's password while one is given), `AUTH_DATABASE` (the users and
their permissions) and `SECRET_KEY_FILE` (the Flask key of the UI's sessions, made once, unless
``$MLFLOW_FLASK_SERVER_SECRET_KEY`` is set), all mode 0600, as a new SQLite backend store is.
No password is printed.

Clients send their credentials from ``$MLFLOW_TRACKING_USERNAME`` and ``$MLFLOW_TRACKING_PASSWORD``
(or ``$MLFLOW_TRACKING_TOKEN``); MLflow's client reads them, for mcgru's commands too.
"""

from __future__ import annotations

import configparser
import importlib.util
import io
import ipaddress
import os
import secrets
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from mcgru.platform import files, home, masking

ADMIN_USER_ENV = "MLFLOW_AUTH_ADMIN_USERNAME"
ADMIN_PASSWORD_ENV = "MLFLOW_AUTH_ADMIN_PASSWORD"
SECRET_KEY_ENV = "MLFLOW_FLASK_SERVER_SECRET_KEY"
DEFAULT_ADMIN = "admin"
MIN_PASSWORD_LENGTH = 12  # MLflow refuses a shorter password (mlflow.utils.validation)
DEFAULT_PERMISSION = "READ"
AUTH_CONFIG = "basic_auth.ini"
AUTH_DATABASE = "basic_auth.db"
SECRET_KEY_FILE = "flask_secret_key"
_SQLITE = "sqlite:///"
_HOST_FLAG = "mcgru server's own --host and --port (make server SERVER_HOST= SERVER_PORT=)"
OWN_OPTIONS = {
    "--host": _HOST_FLAG, "-h": _HOST_FLAG, "--port": _HOST_FLAG, "-p": _HOST_FLAG,
    "--app-name": "mcgru's choice of app: MLflow's basic-auth beyond loopback or with an admin password "
                  f"(--password-file, ${ADMIN_PASSWORD_ENV}), the open one on loopback or with --open",
    "--backend-store-uri": "mcgru server's own --backend-store-uri (or $MLFLOW_BACKEND_STORE_URI; SERVER_STORE=)",
    "--artifacts-destination": "mcgru server's own --artifacts-destination (SERVER_ARTIFACTS=)",
    "--gunicorn-opts": "--uvicorn-opts (mcgru serves with MLflow's default, uvicorn)",
    "--waitress-opts": "--uvicorn-opts (mcgru serves with MLflow's default, uvicorn)",
}
"""``mlflow server`` options that mcgru sets itself, or that could bind another address past its
check (gunicorn's and waitress's options: their binds, config files), and what to use instead."""
UVICORN_BINDS = ("--host", "--port", "--uds", "--fd")
"""uvicorn's options that choose where it listens: refused in ``--uvicorn-opts``."""
STORE_ENV = {"--registry-store-uri": "MLFLOW_REGISTRY_STORE_URI",
             "--default-artifact-root": "MLFLOW_DEFAULT_ARTIFACT_ROOT",
             "--read-replica-backend-store-uri": "MLFLOW_READ_REPLICA_BACKEND_STORE_URI",
             "--workspace-store-uri": "MLFLOW_WORKSPACE_STORE_URI"}
"""``mlflow server``'s store options and the environment variable that gives each without the process list."""


@dataclass(frozen=True)
class ServerCommand:
    """What `mcgru server` runs: ``mlflow`` arguments, the environment to add and one line saying
    what is served to whom (no password in any of them but ``environment``'s)."""

    arguments: list[str]
    environment: dict[str, str]
    description: str
    private_files: tuple[Path, ...] = ()
    """Files that `serve` creates (mode 0600) when missing, before MLflow writes into them: a
    SQLite backend store, the users' database."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` is reachable from this machine only (127.0.0.0/8, ::1, localhost); a
    name other than localhost counts as reachable from elsewhere."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def auth_folder(backend_store_uri: str) -> Path:
    """The folder of an SQLite backend store, else the home's store folder: where the users go."""
    if backend_store_uri.startswith(_SQLITE):
        return Path(backend_store_uri[len(_SQLITE):]).resolve().parent
    return home.store_folder()


def admin_password(password_file: str | os.PathLike | None, environ: dict) -> str | None:
    """The admin's password: the first line of ``password_file``, else ``$MLFLOW_AUTH_ADMIN_PASSWORD``,
    else None.

    Raises:
        ValueError: the file is missing or the password is shorter than `MIN_PASSWORD_LENGTH`.
    """
    if password_file:
        path = Path(password_file)
        if not path.is_file():
            raise ValueError(f"password file {path}: no such file")
        lines = path.read_text().splitlines()
        password = lines[0] if lines else ""
        source = f"the password file {path}"
    else:
        password = environ.get(ADMIN_PASSWORD_ENV)
        source = f"${ADMIN_PASSWORD_ENV}"
    if password is not None and len(password) < MIN_PASSWORD_LENGTH:
        raise ValueError(f"the admin password of {source} has {len(password)} characters; MLflow's basic-auth "
                         f"needs at least {MIN_PASSWORD_LENGTH}")
    return password


def write_auth_config(folder: Path, admin: str, password: str | None) -> Path:
    """``<folder>/basic_auth.ini`` (mode 0600, made anew): MLflow's basic-auth settings, its users
    in ``<folder>/basic_auth.db``, the admin's password only when given (MLflow needs it to
    create the admin, and ignores it once the admin exists)."""
    settings = {"default_permission": DEFAULT_PERMISSION,
                "database_uri": f"{_SQLITE}{folder / AUTH_DATABASE}", "admin_username": admin,
                **({"admin_password": password} if password is not None else {})}
    parser = configparser.ConfigParser(interpolation=None)
    parser["mlflow"] = settings
    text = io.StringIO()
    parser.write(text)
    return files.write_private(folder / AUTH_CONFIG, text.getvalue())


def secret_key(folder: Path, environ: dict) -> str:
    """``$MLFLOW_FLASK_SERVER_SECRET_KEY``, else the key of ``<folder>/flask_secret_key``, made
    once (mode 0600), so that the UI's sessions outlive a restart."""
    if environ.get(SECRET_KEY_ENV):
        return environ[SECRET_KEY_ENV]
    path = folder / SECRET_KEY_FILE
    if not path.is_file():
        files.write_private(path, secrets.token_hex(32))
    return path.read_text().strip()


def refused_option(options: Sequence[str], environ: dict) -> str | None:
    """Why `mcgru server` refuses one of the ``mlflow server`` ``options`` (or what
    ``$MLFLOW_UVICORN_OPTS`` / ``$MLFLOW_GUNICORN_OPTS`` add to them): one line naming the option
    and what to use instead; None when it takes them all. Every spelling counts (``--host=H``,
    ``-h H``, ``-hH``); an option's value is the next argument or what follows its ``=``."""
    options = list(options)
    for index, option in enumerate(options):
        name, value = _option(options, index)
        if masking.masked(option) != option:
            owner = name or (_option(options, index - 1)[0] if index else None)
            instead = f"${STORE_ENV[owner]}" if owner in STORE_ENV else "its environment variable"
            return (f"the MLflow option {owner or ''} {masking.masked(option)} after `--` holds a credential, which "
                    f"the process list would show to every user: give it in {instead} instead")
        if name in OWN_OPTIONS:
            return (f"the MLflow option {name} after `--` would take the server past mcgru's check of who may "
                    f"connect: use {OWN_OPTIONS[name]}")
        if name == "--uvicorn-opts" and (bind := _uvicorn_bind(value)):
            return (f"the MLflow option --uvicorn-opts {bind} would make uvicorn listen elsewhere than mcgru "
                    f"checked: use {_HOST_FLAG}")
    if environ.get("MLFLOW_GUNICORN_OPTS"):
        return f"the MLflow option $MLFLOW_GUNICORN_OPTS (from the environment): use {OWN_OPTIONS['--gunicorn-opts']}"
    if bind := _uvicorn_bind(environ.get("MLFLOW_UVICORN_OPTS")):
        return (f"the MLflow option $MLFLOW_UVICORN_OPTS (from the environment) sets uvicorn's {bind}: unset it "
                f"and use {_HOST_FLAG}")
    return None


def _option(options: list[str], index: int) -> tuple[str | None, str | None]:
    """The name of ``options[index]`` (None for a value) and its value: what follows ``=`` or a
    short option's letter, else the next argument."""
    option = options[index]
    if not option.startswith("-") or option == "-":
        return None, None
    name, equals, value = option.partition("=") if option.startswith("--") else (option[:2], "", option[2:])
    if equals or value:
        return name, value
    return name, options[index + 1] if index + 1 < len(options) else None


def _uvicorn_bind(opts: str | None) -> str | None:
    """The first of uvicorn's `UVICORN_BINDS` in the options ``opts`` (a shell line), or None."""
    try:
        words = shlex.split(opts or "")
    except ValueError:  # unbalanced quotes: uvicorn would refuse them too, mcgru does first
        return opts
    return next((word for word in words if word.partition("=")[0] in UVICORN_BINDS), None)


def server_command(backend_store_uri: str, artifacts: str, host: str, port: int, options: Sequence[str] = (),
                   *, password_file: str | os.PathLike | None = None, serve_open: bool = False,
                   environ: dict | None = None) -> ServerCommand:
    """The ``mlflow server`` of `mcgru server` (the module docstring says when it authenticates),
    writing the basic-auth settings it reads (`write_auth_config`, `secret_key`) when it does.
    The stores go in the environment (``$MLFLOW_BACKEND_STORE_URI``,
    ``$MLFLOW_ARTIFACTS_DESTINATION``), so that a database password is not on the process list.

    Raises:
        ValueError: an MLflow option that mcgru refuses (`refused_option`); an address beyond
            this machine without authentication and without ``serve_open``; ``serve_open`` with a
            password; a bad password or password file; basic-auth without the ``mlflow[auth]`` extra.
    """
    environ = os.environ if environ is None else environ
    if (refusal := refused_option(options, environ)) is not None:
        raise ValueError(refusal)
    password = admin_password(password_file, environ)
    folder = auth_folder(backend_store_uri)
    users = folder / AUTH_DATABASE
    served = f"{masking.masked(backend_store_uri)} (artifacts {masking.masked(str(artifacts))}) on http://{host}:{port}"
    arguments = ["server", "--host", host, "--port", str(port)]
    environment = {"MLFLOW_BACKEND_STORE_URI": backend_store_uri, "MLFLOW_ARTIFACTS_DESTINATION": str(artifacts)}
    store = (Path(backend_store_uri[len(_SQLITE):]),) if backend_store_uri.startswith(_SQLITE) else ()
    if serve_open:
        if password is not None:
            raise ValueError(f"--open (SERVER_OPEN=1) serves without authentication, yet an admin password is "
                             f"given ({'--password-file' if password_file else '$' + ADMIN_PASSWORD_ENV}): "
                             "leave out one of them")
        who = "anyone who reaches it" if not is_loopback(host) else "this machine's users"
        return ServerCommand([*arguments, *options], environment, f"serving {served}, open to {who}", store)
    if password is None and not has_users(users):
        if is_loopback(host):
            return ServerCommand([*arguments, *options], environment,
                                 f"serving {served}, open to this machine's users", store)
        raise ValueError(
            f"refusing to serve {masking.masked(backend_store_uri)} on {host}, beyond this machine, without "
            f"authentication: set ${ADMIN_PASSWORD_ENV} or SERVER_PASSWORD_FILE=FILE (--password-file, at least "
            f"{MIN_PASSWORD_LENGTH} characters) for MLflow's basic-auth, or SERVER_OPEN=1 (--open) to let anyone "
            "who reaches it read, write and delete runs")
    if importlib.util.find_spec("flask_wtf") is None:
        raise ValueError("MLflow's basic-auth app needs Flask-WTF: pip install 'mlflow[auth]' (mcgru's "
                         "dependencies hold it: pip install -e . again)")
    admin = environ.get(ADMIN_USER_ENV) or DEFAULT_ADMIN
    config = write_auth_config(folder, admin, password)
    environment.update({"MLFLOW_AUTH_CONFIG_PATH": str(config), SECRET_KEY_ENV: secret_key(folder, environ)})
    if password is not None:
        environment[ADMIN_PASSWORD_ENV] = password  # MLflow >= 3.x reads it before the file
    if users.is_file():
        users.chmod(0o600)  # the password hashes: one made by an older mcgru had the umask's mode
    return ServerCommand(
        [*arguments, "--app-name", "basic-auth", *options], environment,
        f"serving {served} with MLflow's basic-auth: users in {users} (admin {admin!r}), "
        f"{DEFAULT_PERMISSION} for users other than an experiment's creator; clients set "
        "MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD", (*store, users))


def has_users(users: Path) -> bool:
    """Whether the users' database ``users`` holds anything (`serve` creates it empty first)."""
    return users.is_file() and users.stat().st_size > 0


def serve(command: ServerCommand) -> None:
    """Print ``command``'s description, create its `private_files` (mode 0600) and replace this
    process with its ``mlflow server``."""
    print(f"mcgru server: {command.description}", file=sys.stderr, flush=True)
    for path in command.private_files:
        files.create_private(path)
    mlflow = str(Path(sys.executable).with_name("mlflow"))
    os.execve(mlflow, [mlflow, *command.arguments], {**os.environ, **command.environment})
