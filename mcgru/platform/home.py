"""Where a user's results live: one folder, the *home*, found the same way by every command.

The home is ``$MCGRU_HOME`` when set; else the project root, the nearest folder from the
working directory up that holds an ``mlruns/`` folder, a ``.git`` or a ``pyproject.toml`` (in a
checkout of mcgru: the checkout, from any of its subfolders); else the working directory (an
installed mcgru used outside any project). Every default below is derived from it, so a
command run from a subfolder finds the runs, datasets and tuned configs of the project:

- ``mlruns/mlflow.db``: the default MLflow store (``$MLFLOW_TRACKING_URI`` or a given tracking
  URI wins), its artifacts in ``mlruns/artifacts/``, Lightning's checkpoints in
  ``mlruns/checkpoints/``; ``mlruns/optuna.db``: the default Optuna storage;
- ``data/``: the datasets (``$MCGRU_DATA_DIR`` or ``data.data_dir`` wins);
- ``tuned/<case>-<model>-<preset>.yaml``: what `mcgru tune` writes and ``--tuned`` reads.
"""

from __future__ import annotations

import os
from pathlib import Path

HOME_ENV = "MCGRU_HOME"
TRACKING_URI_ENV = "MLFLOW_TRACKING_URI"
STORE_FOLDER = "mlruns"


def root() -> Path:
    """The home folder (absolute): ``$MCGRU_HOME``, else the project root, else the working directory."""
    if os.environ.get(HOME_ENV):
        return Path(os.environ[HOME_ENV]).expanduser().resolve()
    here = Path.cwd()
    for folder in (here, *here.parents):
        if (folder / STORE_FOLDER).is_dir() or (folder / ".git").exists() or (folder / "pyproject.toml").is_file():
            return folder
    return here


def store_folder() -> Path:
    """``<home>/mlruns``: the default MLflow store's folder (and the Optuna storage's)."""
    return root() / STORE_FOLDER


def local_store_uri() -> str:
    """``sqlite:///<home>/mlruns/mlflow.db``: the home's own MLflow store."""
    return f"sqlite:///{store_folder() / 'mlflow.db'}"


def tracking_uri() -> str:
    """The default MLflow tracking URI: ``$MLFLOW_TRACKING_URI``, else `local_store_uri`."""
    return os.environ.get(TRACKING_URI_ENV) or local_store_uri()


def optuna_storage_uri() -> str:
    """``sqlite:///<home>/mlruns/optuna.db``: the default Optuna storage."""
    return f"sqlite:///{store_folder() / 'optuna.db'}"


def data_dir() -> Path:
    """``<home>/data``: the default dataset folder (`mcgru.data.cache.resolve_data_dir`)."""
    return root() / "data"


def tuned_dir() -> Path:
    """``<home>/tuned``: the default folder of tuned configs."""
    return root() / "tuned"


def tuned_path(case: str, model: str, preset: str, folder: str | os.PathLike | None = None) -> Path:
    """``<folder>/<case>-<model>-<preset>.yaml`` (default folder `tuned_dir`): the best parameters
    of the study of ``case`` x ``model`` whose trials trained on ``preset``."""
    return Path(folder or tuned_dir()) / f"{case}-{model}-{preset}.yaml"
