"""Who may write to the shared tracking server, and no secret in a run, for real.

Without a server: `make server` on an address beyond this machine refuses to start without
authentication (nothing written, no port bound), `mcgru.tracking.server` writes MLflow's
basic-auth settings (mode 0600) and refuses contradictory or weak settings.

With a server (`make server` running MLflow's basic-auth app, tests/servers.py; marked long):
a request without credentials is refused (401), reads included, and a training without them
stops with one line before building any data; a training whose tracking URI carries the
admin's credentials logs its whole run, and no param, tag, metric key, artifact (run and logged
model, downloaded) nor file of the server's store holds the password; clients authenticated by
``$MLFLOW_TRACKING_USERNAME`` / ``$MLFLOW_TRACKING_PASSWORD`` evaluate that run; another user
reads it but may not write into the admin's experiment (403, one line)."""

from __future__ import annotations

import configparser
import contextlib
import io
import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import mlflow
import pytest
import yaml
from mlflow import MlflowClient
from mlflow.exceptions import MlflowException
from servers import REPOSITORY, basic_auth_server, command_lines, free_port, make_run, postgres_server, serving

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import TrackingConfig
from mcgru.tracking import server as tracking_server

SECRET = "Tr0ub4dor&3-horse"  # the admin's password; "&" and "-" need no escaping in a URL's userinfo
USER, USER_SECRET = "bob", "bob-password-long"
CLIENT_ENV = ("MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_TOKEN")

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(autouse=True)
def no_client_credentials(monkeypatch):
    """Each test gives its credentials itself."""
    for name in (*CLIENT_ENV, tracking_server.ADMIN_PASSWORD_ENV, tracking_server.ADMIN_USER_ENV):
        monkeypatch.delenv(name, raising=False)


# -- without a server ------------------------------------------------------------------------------

def test_make_server_beyond_this_machine_without_authentication_refuses_before_starting(tmp_path):
    if shutil.which("make") is None:
        pytest.skip("'make' not found")
    port = free_port()
    venv = Path(sys.executable).parent.parent
    environment = {k: v for k, v in os.environ.items() if k != tracking_server.ADMIN_PASSWORD_ENV}
    done = subprocess.run(
        ["make", "-s", "-o", str(venv / ".installed"), "server", f"VENV={venv}", "SERVER_HOST=0.0.0.0",
         f"SERVER_PORT={port}", f"SERVER_STORE=sqlite:///{tmp_path}/store/mlflow.db",
         f"SERVER_ARTIFACTS={tmp_path}/store/artifacts"],
        cwd=REPOSITORY, env=environment, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    [line] = [line for line in done.stderr.splitlines() if line.startswith("mcgru server:")]
    assert "refusing to serve" in line and "on 0.0.0.0" in line and "without authentication" in line
    assert "MLFLOW_AUTH_ADMIN_PASSWORD" in line and "SERVER_OPEN=1" in line, line
    assert not (tmp_path / "store").exists()  # no store, no settings written
    with socket.socket() as s:  # and nothing listens on the port
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_basic_auth_settings_are_private_and_the_password_is_only_in_them(tmp_path):
    store = f"sqlite:///{tmp_path}/mlflow.db"
    command = tracking_server.server_command(store, str(tmp_path / "artifacts"), "0.0.0.0", 5000, ["--workers", "1"],
                                             environ={tracking_server.ADMIN_PASSWORD_ENV: SECRET})
    assert command.arguments[-3:] == ["basic-auth", "--workers", "1"] and "--app-name" in command.arguments
    assert SECRET not in " ".join(command.arguments) and SECRET not in command.description
    assert store not in command.arguments and command.environment["MLFLOW_BACKEND_STORE_URI"] == store
    ini = Path(command.environment["MLFLOW_AUTH_CONFIG_PATH"])
    assert ini == tmp_path / tracking_server.AUTH_CONFIG
    parser = configparser.ConfigParser(interpolation=None)
    parser.read(ini)
    settings = dict(parser["mlflow"])
    assert settings == {"default_permission": "READ", "database_uri": f"sqlite:///{tmp_path}/basic_auth.db",
                        "admin_username": "admin", "admin_password": SECRET}
    key = tmp_path / tracking_server.SECRET_KEY_FILE
    for path in (ini, key):
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert command.environment[tracking_server.SECRET_KEY_ENV] == key.read_text().strip()
    # a restart over the same folder keeps the key (the UI's sessions) and, once the users
    # exist, stays authenticated without any password, on any address
    (tmp_path / tracking_server.AUTH_DATABASE).write_bytes(b"SQLite format 3\0")
    again = tracking_server.server_command(store, str(tmp_path / "artifacts"), "127.0.0.1", 5000, environ={})
    assert "basic-auth" in again.arguments and again.environment[tracking_server.SECRET_KEY_ENV] == \
        command.environment[tracking_server.SECRET_KEY_ENV]
    parser = configparser.ConfigParser(interpolation=None)
    parser.read(ini)
    assert "admin_password" not in parser["mlflow"]  # the password is no longer on disk


def test_a_password_file_is_read_and_bad_settings_are_refused_in_one_line(tmp_path):
    store, artifacts = f"sqlite:///{tmp_path}/mlflow.db", str(tmp_path / "artifacts")
    secret_file = tmp_path / "password"
    secret_file.write_text(SECRET + "\n")
    command = tracking_server.server_command(store, artifacts, "10.0.0.5", 5000, password_file=secret_file, environ={})
    assert command.environment[tracking_server.ADMIN_PASSWORD_ENV] == SECRET and "basic-auth" in command.arguments
    refused = {
        "open and a password": dict(host="0.0.0.0", serve_open=True,
                                    environ={tracking_server.ADMIN_PASSWORD_ENV: SECRET}),
        "a short password": dict(host="0.0.0.0", environ={tracking_server.ADMIN_PASSWORD_ENV: "short"}),
        "no such password file": dict(host="0.0.0.0", password_file=tmp_path / "missing", environ={}),
        "a host name": dict(host="mlflow-host", environ={}),
    }
    messages = {}
    for case, kwargs in refused.items():
        with pytest.raises(ValueError) as error:
            tracking_server.server_command(store, artifacts, port=5000, **kwargs)
        messages[case] = str(error.value)
    assert "leave out one of them" in messages["open and a password"]
    assert "has 5 characters" in messages["a short password"] and "12" in messages["a short password"]
    assert "no such file" in messages["no such password file"]
    assert "refusing to serve" in messages["a host name"] and "on mlflow-host" in messages["a host name"]
    assert all("\n" not in m and SECRET not in m for m in messages.values())


def test_loopback_is_open_without_a_password_and_open_elsewhere_only_when_asked(tmp_path):
    store, artifacts = f"sqlite:///{tmp_path}/mlflow.db", str(tmp_path / "artifacts")
    for host in ("127.0.0.1", "localhost", "::1"):
        local = tracking_server.server_command(store, artifacts, host, 5000, environ={})
        assert "--app-name" not in local.arguments and "open to this machine's users" in local.description
    asked = tracking_server.server_command(store, artifacts, "0.0.0.0", 5000, serve_open=True, environ={})
    assert "--app-name" not in asked.arguments and "open to anyone who reaches it" in asked.description
    assert not list(tmp_path.iterdir())  # an open server writes no auth settings


DB_SECRET = "Pg/s3cret@with:chars"  # a database password, unescaped as SQLAlchemy takes it


@pytest.mark.parametrize("options, named", [
    (["--host", "0.0.0.0"], "--host"), (["--workers", "1", "--host=0.0.0.0"], "--host"),
    (["-h", "0.0.0.0"], "--host"), (["-h0.0.0.0"], "--host"), (["--port", "80"], "--port"), (["-p80"], "--port"),
    (["--app-name", "basic-auth"], "--password-file"), (["--app-name=basic-auth"], "--password-file"),
    (["--uvicorn-opts", "--host 0.0.0.0"], "--host"), (["--uvicorn-opts=--workers 2 --uds /tmp/s"], "--host"),
    (["--gunicorn-opts", "--bind 0.0.0.0:80"], "--uvicorn-opts"), (["--waitress-opts=--listen=*:80"], "--uvicorn-opts"),
    (["--backend-store-uri", "sqlite:///other.db"], "--backend-store-uri"),
    (["--artifacts-destination", "/elsewhere"], "--artifacts-destination"),
    (["--registry-store-uri", f"postgresql://u:{DB_SECRET}@db/registry"], "$MLFLOW_REGISTRY_STORE_URI"),
])
def test_mlflow_options_that_move_the_server_or_hold_a_secret_are_refused_before_anything(
        tmp_path, monkeypatch, capsys, options, named):
    """`mcgru server -- --host 0.0.0.0` bound every address without the basic-auth app (mcgru
    checked its own --host only): every spelling of an option that changes the address or the
    app, or that would put a credential on the process list, is refused in one line naming what
    to use instead, before anything is written or started."""
    served = []
    monkeypatch.setattr(tracking_server, "serve", served.append)
    code = main(["server", "--backend-store-uri", f"sqlite:///{tmp_path}/store/mlflow.db",
                 "--artifacts-destination", str(tmp_path / "store" / "artifacts"), "--", *options])
    [line] = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and not served and line.startswith("mcgru server: error: the MLflow option "), line
    assert named in line and DB_SECRET not in line, line
    assert not (tmp_path / "store").exists()


def test_mlflow_options_from_the_environment_are_held_to_the_same_rules(tmp_path):
    store, artifacts = f"sqlite:///{tmp_path}/mlflow.db", str(tmp_path / "artifacts")
    for environ in ({"MLFLOW_UVICORN_OPTS": "--host 0.0.0.0"}, {"MLFLOW_GUNICORN_OPTS": "--workers 2"}):
        with pytest.raises(ValueError, match="MLFLOW_(UVICORN|GUNICORN)_OPTS"):
            tracking_server.server_command(store, artifacts, "127.0.0.1", 5000, environ=environ)
    harmless = tracking_server.server_command(store, artifacts, "127.0.0.1", 5000,
                                              ["--workers", "2", "--uvicorn-opts", "--timeout-keep-alive 30",
                                               "--expose-prometheus", str(tmp_path / "metrics")], environ={})
    assert harmless.arguments[-6:] == ["--workers", "2", "--uvicorn-opts", "--timeout-keep-alive 30",
                                       "--expose-prometheus", str(tmp_path / "metrics")]


def test_the_server_takes_its_stores_through_the_environment_and_makes_its_files_private(tmp_path, monkeypatch):
    """No store on `mlflow server`'s command line (`ps` shows it to every user); the SQLite store and
    the users' database are made mode 0600 before MLflow writes into them."""
    database = f"postgresql://mcgru:{DB_SECRET}@db-host/mlflow"
    command = tracking_server.server_command(database, f"s3://key:{DB_SECRET}@bucket/a", "127.0.0.1", 5000, environ={})
    assert DB_SECRET not in " ".join(command.arguments) and DB_SECRET not in command.description
    assert command.environment["MLFLOW_BACKEND_STORE_URI"] == database
    assert command.environment["MLFLOW_ARTIFACTS_DESTINATION"] == f"s3://key:{DB_SECRET}@bucket/a"
    started = []
    monkeypatch.setattr(os, "execve", lambda path, argv, env: started.append((argv, env)))
    local = tracking_server.server_command(f"sqlite:///{tmp_path}/mlflow.db", str(tmp_path / "artifacts"),
                                           "0.0.0.0", 5000, environ={tracking_server.ADMIN_PASSWORD_ENV: SECRET})
    tracking_server.serve(local)
    [(argv, env)] = started
    assert env["MLFLOW_BACKEND_STORE_URI"] == f"sqlite:///{tmp_path}/mlflow.db"
    assert "--artifacts-destination" not in argv and env["MLFLOW_ARTIFACTS_DESTINATION"] == str(tmp_path / "artifacts")
    for name in ("mlflow.db", tracking_server.AUTH_DATABASE, tracking_server.AUTH_CONFIG,
                 tracking_server.SECRET_KEY_FILE):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o600, name
    # an empty users' database is no users yet: without a password, beyond loopback, still refused
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / tracking_server.AUTH_DATABASE).touch()
    with pytest.raises(ValueError, match="refusing to serve"):
        tracking_server.server_command(f"sqlite:///{tmp_path}/elsewhere/mlflow.db", str(tmp_path / "artifacts"),
                                       "0.0.0.0", 5000, environ={})


# -- with a server ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("auth-server")
    with basic_auth_server(root, SECRET) as url:
        yield url, root


def _credentialed(url: str, user: str = "admin", password: str = SECRET) -> str:
    return url.replace("http://", f"http://{user}:{password}@")


def _status(request: urllib.request.Request) -> int:
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status
    except urllib.error.HTTPError as err:
        return err.code


@pytest.mark.long  # starts the tracking server: run by `make test-long`
def test_a_request_without_credentials_is_refused_and_a_training_stops_before_any_work(server, tmp_path, capsys):
    url, _ = server
    create = urllib.request.Request(f"{url}/api/2.0/mlflow/experiments/create", method="POST",
                                    data=json.dumps({"name": "anonymous"}).encode(),
                                    headers={"Content-Type": "application/json"})
    assert _status(create) == 401
    assert _status(urllib.request.Request(f"{url}/api/2.0/mlflow/experiments/search?max_results=5")) == 401
    with pytest.raises(MlflowException) as refused:
        MlflowClient(url).create_experiment("anonymous")
    assert refused.value.get_http_status_code() == 401
    empty = tmp_path / "data"
    empty.mkdir()
    code = main(["train", "linear", "--preset", "smoke", "--set", f"tracking.tracking_uri={url}",
                 "--set", f"data.data_dir={empty}", "--set", f"tracking.checkpoint_dir={tmp_path / 'ckpt'}"])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and error.startswith("mcgru train: error: the MLflow server at") and "(401" in error, error
    assert "MLFLOW_TRACKING_USERNAME" in error and "MLFLOW_TRACKING_PASSWORD" in error
    assert list(empty.iterdir()) == []  # refused before the dataset was built
    admin = MlflowClient(_credentialed(url))
    assert admin.get_experiment_by_name("anonymous") is None


@pytest.fixture(scope="module")
def trained(server, data_dir, tmp_path_factory):
    """`mcgru train linear --preset smoke` whose tracking URI holds the admin's credentials (none
    in the environment): run id, what it printed (stdout and stderr), local checkpoint folder."""
    url, _ = server
    checkpoints = tmp_path_factory.mktemp("checkpoints")
    printed = io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(printed), \
            contextlib.redirect_stderr(printed):
        for name in CLIENT_ENV:
            patch.delenv(name, raising=False)
        code = main(["train", "linear", "--preset", "smoke", "--set", f"tracking.tracking_uri={_credentialed(url)}",
                     "--set", f"data.data_dir={data_dir}", "--set", f"tracking.checkpoint_dir={checkpoints}",
                     "--set", "tracking.experiment=admin-runs"])
    assert code == 0, printed.getvalue()[-3000:]
    run_id = printed.getvalue().split("run_id")[1].split()[0]
    return run_id, printed.getvalue(), checkpoints


def _files(root: Path) -> dict[str, bytes]:
    return {str(path.relative_to(root)): path.read_bytes() for path in sorted(root.rglob("*")) if path.is_file()}


@pytest.mark.long
def test_a_training_with_credentials_in_its_uri_logs_its_run_and_no_secret(server, trained, tmp_path):
    url, root = server
    run_id, printed, checkpoints = trained
    admin = MlflowClient(_credentialed(url))
    run = admin.get_run(run_id)
    assert run.info.status == "FINISHED"
    assert len(admin.get_metric_history(run_id, "val/loss")) == 2 and "test/r2" in run.data.metrics
    # what a reader of the run sees: params, tags, metric keys, the experiment's tags, every
    # artifact of the run and of its logged model, downloaded, and the registered version
    experiment = admin.get_experiment(run.info.experiment_id)
    shown = {"params": json.dumps(run.data.params), "tags": json.dumps(run.data.tags),
             "metric keys": json.dumps(sorted(run.data.metrics)), "experiment": json.dumps(experiment.tags)}
    downloaded = Path(mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path="",
                                                          tracking_uri=_credentialed(url),
                                                          dst_path=str(tmp_path / "run")))
    files = _files(downloaded)
    assert {"config.yaml", "checkpoint/best.pt", "test/subsets.csv", "test/predictions.npz"} <= set(files)
    models = admin.search_logged_models(experiment_ids=[run.info.experiment_id])
    assert [m.source_run_id for m in models] == [run_id]
    for model in models:
        shown[f"model {model.model_id}"] = json.dumps([model.tags, model.params])
        folder = mlflow.artifacts.download_artifacts(artifact_uri=model.artifact_location,
                                                     tracking_uri=_credentialed(url),
                                                     dst_path=str(tmp_path / model.model_id))
        files.update({f"model/{k}": v for k, v in _files(Path(folder)).items()})
    versions = admin.search_model_versions(f"run_id = '{run_id}'")
    assert versions and all(v.status == "READY" for v in versions)
    shown["model versions"] = json.dumps([[v.source, v.tags] for v in versions])
    # what the server and this machine keep: the server's store and artifact folder, the log, the
    # local checkpoints (every Lightning checkpoint holds the config), what the command printed
    kept = {f"server/{k}": v for k, v in _files(root).items()
            if k not in (tracking_server.AUTH_CONFIG,)}  # the server's own settings hold the admin password
    kept.update({f"checkpoints/{k}": v for k, v in _files(checkpoints).items()})
    assert any(k.endswith(".ckpt") for k in kept) and "server/mlflow.db" in kept
    holding = ([name for name, text in shown.items() if SECRET in text]
               + [name for name, data in {**files, **kept}.items() if SECRET.encode() in data]
               + (["printed"] if SECRET in printed else []))
    assert holding == [], f"the password is in {holding}"
    # the URI was logged, masked: the search above looked where it would have been
    masked = _credentialed(url, password="***")
    assert run.data.params["tracking.tracking_uri"] == masked
    assert yaml.safe_load(files["config.yaml"])["tracking"]["tracking_uri"] == masked
    assert masked.encode() in files["checkpoint/best.pt"] and masked.encode() in kept["server/mlflow.db"]
    # the server's files, made at its first start, are its owner's only; no process shows the
    # password (the server has it in its environment)
    for name in ("mlflow.db", tracking_server.AUTH_DATABASE, tracking_server.AUTH_CONFIG,
                 tracking_server.SECRET_KEY_FILE):
        assert stat.S_IMODE((root / name).stat().st_mode) == 0o600, name
    assert [line for line in command_lines().values() if SECRET in line] == []
    print(f"\nno secret in run {run_id}: {len(shown)} metadata groups, {len(files)} artifact files, "
          f"{len(kept)} server and checkpoint files searched")


@pytest.mark.long
def test_environment_credentials_evaluate_the_run_and_another_user_reads_but_may_not_write(
        server, trained, data_dir, tmp_path, monkeypatch, capsys):
    url, _ = server
    run_id, _, _ = trained
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "admin")
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", SECRET)
    # the logged config.yaml has a masked URI; read back, the store asked is used
    store = tracking.Store.from_config(TrackingConfig(tracking_uri=url))
    assert tracking.run_config(store, run_id).tracking.tracking_uri == url
    assert main(["evaluate", run_id, "--tracking-uri", url]) == 0
    assert "farfield/r2" in MlflowClient(url).get_run(run_id).data.metrics
    # an unknown run of a credentialed URI: one line, the password masked
    assert main(["evaluate", "no-such-run", "--tracking-uri", _credentialed(url)]) == 2
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no run 'no-such-run' in http://admin:***@" in error and SECRET not in error, error
    # another user: created by the admin, reads every run (READ), may not write into the
    # admin's experiment
    from mlflow.server import get_app_client

    get_app_client("basic-auth", tracking_uri=url).create_user(USER, USER_SECRET)
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", USER)
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", USER_SECRET)
    assert MlflowClient(url).get_run(run_id).info.status == "FINISHED"
    code = main(["train", "linear", "--preset", "smoke", "--set", f"tracking.tracking_uri={url}",
                 "--set", f"data.data_dir={data_dir}", "--set", f"tracking.checkpoint_dir={tmp_path}",
                 "--set", "tracking.experiment=admin-runs"])
    error = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2 and "(403, permission denied) of 'bob'" in error, error
    with pytest.raises(MlflowException) as refused:
        MlflowClient(url).set_tag(run_id, "written-by", USER)
    assert refused.value.get_http_status_code() == 403
    assert "written-by" not in MlflowClient(url).get_run(run_id).data.tags


@pytest.mark.long  # a PostgreSQL server, `make ui` and `make server` over it
def test_ui_and_server_over_a_credentialed_database_keep_its_password_off_the_process_list(tmp_path):
    """`make ui` and `make server` over a PostgreSQL store whose URL holds a password, given in the
    environment as the Makefile says (UI_STORE=, SERVER_STORE=): while both serve, no process's
    command line (`ps`), no log and no file of theirs shows it, escaped or not (`mlflow ui` had it
    on its command line)."""
    password = "Pg/s3cret@e2e:ui"
    secrets = (password, urllib.parse.quote(password, safe=""))
    environment = {**os.environ, "MLFLOW_TRACKING_URI": "", "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false",
                   "MLFLOW_WORKERS": "1"}
    ui_port, server_port = free_port(), free_port()
    with postgres_server("mlflow") as url:  # it trusts local logins: the password is carried, not checked
        store = url.replace("mcgru@", f"mcgru:{secrets[1]}@")
        ui = make_run("ui", UI_PORT=str(ui_port))
        server = make_run("server", SERVER_PORT=str(server_port), SERVER_OPTS="--workers 1",
                          SERVER_ARTIFACTS=str(tmp_path / "artifacts"))
        with serving(ui, f"http://127.0.0.1:{ui_port}/health", tmp_path / "ui.log", "make ui", cwd=tmp_path,
                     env={**environment, "UI_STORE": store}, start_s=300), \
                serving(server, f"http://127.0.0.1:{server_port}/health", tmp_path / "server.log", "make server",
                        cwd=tmp_path, env={**environment, "SERVER_STORE": store}, start_s=300):
            lines = list(command_lines().values())
            shown = [line for line in lines if any(secret in line for secret in secrets)]
            served = [line for line in lines if " ui --host 127.0.0.1" in line or " server --host 127.0.0.1" in line]
    assert shown == [], shown
    assert len(served) >= 2, lines  # the two MLflow processes were there to look at
    holding = [name for name, data in _files(tmp_path).items() if any(s.encode() in data for s in secrets)]
    assert holding == [], f"the password is in {holding}"
