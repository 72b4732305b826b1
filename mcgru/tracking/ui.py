"""The MLflow UI over mcgru's store: the address of a run's page, the command that serves it,
and `serve_ui` (`make ui`), which serves a local store.

Addresses open the UI in model-training mode (`mcgru.tracking.descriptions.ui_path`); a tracking
server serves its own UI, a local store is served on `UI_HOST`:`UI_PORT`. `serve_ui` hands
``mlflow ui`` the store through its environment (``$MLFLOW_BACKEND_STORE_URI``,
``$MLFLOW_DEFAULT_ARTIFACT_ROOT``, which MLflow's command line reads), never its arguments: the
process list shows those to every user of the machine, a database password included.
"""

from __future__ import annotations

import os
import shlex
import sys
import urllib.parse
from pathlib import Path

from mcgru.config import TrackingConfig
from mcgru.platform import masking
from mcgru.tracking import descriptions
from mcgru.tracking.store import Store, is_server

UI_HOST, UI_PORT = "127.0.0.1", 5000


def ui_url(tracking_uri: str, experiment_id: str, run_id: str | None = None, tab: str = "", *,
           port: int = UI_PORT) -> str:
    """Address of an experiment's run list (or a run) in the MLflow UI, in model-training mode:
    the tracking server's, or `ui_command`'s (127.0.0.1:``port``) for a local store."""
    if is_server(tracking_uri):  # without credentials: the browser asks for them
        parts = urllib.parse.urlsplit(tracking_uri)
        base = parts._replace(netloc=parts.netloc.rpartition("@")[2]).geturl()
    else:
        base = f"http://{UI_HOST}:{port}"
    return f"{base.rstrip('/')}/#{descriptions.ui_path(experiment_id, run_id, tab)}"


def ui_arguments(store: Store, host: str = UI_HOST, port: int = UI_PORT) -> list[str] | None:
    """The arguments of ``mlflow`` that serve the MLflow UI over a local store (``ui
    --backend-store-uri ...``), None for a tracking server (it serves its own UI)."""
    if is_server(store.tracking_uri):
        return None
    artifacts = [] if store.artifact_root is None else ["--default-artifact-root", store.artifact_root]
    return ["ui", "--backend-store-uri", store.tracking_uri, *artifacts, "--host", host, "--port", str(port)]


def ui_command(store: Store, host: str = UI_HOST, port: int = UI_PORT) -> str | None:
    """The shell command of `ui_arguments` (``mlflow ui --backend-store-uri ...``), None for a
    tracking server."""
    arguments = ui_arguments(store, host, port)
    return None if arguments is None else shlex.join(["mlflow", *arguments])


def ui_hint(store: Store, experiment_id: str, run_id: str | None = None, tab: str = "") -> str:
    """One line for the end of a command: the store used, the page of the run (or experiment)
    in the MLflow UI, and for a local store the command that serves that page (credentials masked)."""
    command = ui_command(store)
    return masking.masked(
        f"MLflow store {store.tracking_uri}; in the UI: {ui_url(store.tracking_uri, experiment_id, run_id, tab)}"
        + (f" (serve it: {command})" if command else ""))


def ui_environment(store: Store) -> dict[str, str]:
    """The environment that gives ``mlflow ui`` a local store (`ui_arguments` without its store):
    ``$MLFLOW_BACKEND_STORE_URI`` and, when set, ``$MLFLOW_DEFAULT_ARTIFACT_ROOT``."""
    artifacts = {} if store.artifact_root is None else {"MLFLOW_DEFAULT_ARTIFACT_ROOT": store.artifact_root}
    return {"MLFLOW_BACKEND_STORE_URI": store.tracking_uri, **artifacts}


def serve_ui(tracking_uri: str | None = None, port: int = UI_PORT) -> None:
    """`make ui`: print the run list's address in model-training mode and replace this process
    with ``mlflow ui`` on 127.0.0.1:``port`` (the address `ui_url` gives; 5000 by default) over a
    local store: mcgru's default, or ``tracking_uri``, handed over in the environment
    (`ui_environment`), so that ``ps`` shows no password of it.

    Raises:
        ValueError: ``tracking_uri`` is a tracking server's (it serves its own UI).
    """
    store = Store.of(tracking_uri)
    if is_server(store.tracking_uri):
        raise ValueError(f"{masking.masked(store.tracking_uri)} is a tracking server: open it, it serves its own UI")
    experiment = TrackingConfig().experiment
    print("open", ui_url(store.tracking_uri, store.experiment_id(experiment), port=port),
          f"(model-training mode) for {masking.masked(store.tracking_uri)}", flush=True)
    mlflow = str(Path(sys.executable).with_name("mlflow"))
    os.execve(mlflow, [mlflow, "ui", "--host", UI_HOST, "--port", str(port)], {**os.environ, **ui_environment(store)})
