"""MLflow: the store, one run per training (named, tagged), params, evaluation artifacts.

Default store: `sqlite:///<home>/mlruns/mlflow.db` with artifacts under `<home>/mlruns/artifacts`
(`mcgru.platform.home`: ``$MCGRU_HOME`` or the project root, whatever the working directory; MLflow >= 3.14
refuses a plain `./mlruns` file store); ``$MLFLOW_TRACKING_URI`` or `tracking.tracking_uri` may
name another store or a remote server. All calls go through an explicit
`MlflowClient(tracking_uri)`, never the global MLflow state, so runs of different stores can be
made in one process. Reading creates nothing (`Store.find_run`); a new local SQLite store is
created by the first write, by one process at a time, under the lock `<db>.lock`
(`mcgru.platform.locking`): processes started together against a new store otherwise race inside
MLflow's table migrations.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import datetime
import functools
import logging
import os
import subprocess
import tempfile
import urllib.parse
from pathlib import Path

import mlflow
import numpy as np
import yaml
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient
from mlflow.utils.file_utils import local_file_uri_to_path
from mlflow.utils.mlflow_tags import MLFLOW_GIT_COMMIT, MLFLOW_PARENT_RUN_ID, MLFLOW_RUN_NAME

from mcgru.config import Config, TrackingConfig, validate
from mcgru.evaluation import Evaluation, reports
from mcgru.platform import files, home, locking, masking
from mcgru.tracking import descriptions

_SQLITE = "sqlite:///"
CHECKPOINT_ARTIFACT = "checkpoint/best.pt"
PREDICTIONS_ARTIFACT = "test/predictions.npz"
SUBSETS_ARTIFACT = "test/subsets.csv"
CONFIG_ARTIFACT = "config.yaml"
TAG_CHECKPOINT_DIR = "mcgru.checkpoint_dir"
TAG_OPEN_TOKEN = "mcgru.open_token"
TAG_PENDING = "mcgru.pending"
"""Run tag of a run that is not complete: what it lacks and the command that logs it (`mcgru.tracking.outbox`)."""
_CREATED_STORES: set[str] = set()
_ADMITTED: set[str] = set()  # the servers that accepted this process's credentials


def create_store(tracking_uri: str) -> None:
    """Make sure the store of `tracking_uri` exists, creating a local SQLite one (MLflow's table
    migrations) under the lock `<db>.lock`, once per process; other URIs are left to MLflow. A new
    database file is made mode 0600 before MLflow writes into it (SQLite gives its journal the
    same mode): the runs' params and tags are its owner's only."""
    if not tracking_uri.startswith(_SQLITE) or tracking_uri in _CREATED_STORES:
        return
    db = Path(tracking_uri[len(_SQLITE):])
    db.parent.mkdir(parents=True, exist_ok=True)
    lock = db.with_name(db.name + ".lock")
    with locking.exclusive(lock, f"the creation of the MLflow store {db}", level=logging.INFO):
        files.create_private(db)  # an empty file is an empty SQLite database
        MlflowClient(tracking_uri)  # builds the store: creates and migrates its tables if needed
    _CREATED_STORES.add(tracking_uri)


def is_server(tracking_uri: str) -> bool:
    """Whether ``tracking_uri`` is a tracking server's (HTTP), not a local or database store."""
    return tracking_uri.startswith(("http://", "https://"))


def refusal(err: Exception, tracking_uri: str) -> str | None:
    """One line for a tracking server's refusal of a request (HTTP 401: no or wrong credentials;
    403: the user may not do that), naming the server and what to set; None for other errors."""
    status = err.get_http_status_code() if isinstance(err, MlflowException) and is_server(tracking_uri) else None
    server = f"the MLflow server at {masking.masked(tracking_uri)}"
    if status == 401:
        return (f"{server} refused the request (401, not authenticated): set MLFLOW_TRACKING_USERNAME and "
                "MLFLOW_TRACKING_PASSWORD (or MLFLOW_TRACKING_TOKEN) to a user of that server")
    if status == 403:
        user = os.environ.get("MLFLOW_TRACKING_USERNAME", "this user")
        return (f"{server} refused the request (403, permission denied) of {user!r}: its admin grants EDIT on "
                "the experiment, or log to an experiment of your own (--set tracking.experiment=NAME)")
    return None


@contextlib.contextmanager
def server_access(tracking_uri: str):
    """Turn a tracking server's refusal inside (`refusal`) into a ValueError of one line."""
    try:
        yield
    except MlflowException as err:
        line = refusal(err, tracking_uri)
        if line is None:
            raise
        raise ValueError(line) from None


def check_access(tracking_uri: str) -> None:
    """Make sure a tracking server accepts this process's credentials (one request, once per
    process and server), before any work depends on it.

    Raises:
        ValueError: the server refused (`refusal`).
    """
    if not is_server(tracking_uri) or tracking_uri in _ADMITTED:
        return
    with server_access(tracking_uri):
        MlflowClient(tracking_uri).search_experiments(max_results=1)
    _ADMITTED.add(tracking_uri)


@dataclasses.dataclass(frozen=True)
class Store:
    """Where runs go: tracking URI, experiments' artifact root (URI or None for the server's
    default) and the local folder of Lightning's resumable checkpoints."""

    tracking_uri: str
    artifact_root: str | None
    checkpoint_dir: Path

    @classmethod
    def from_config(cls, config: Config | TrackingConfig) -> "Store":
        """The store of a config's (or of a) `tracking` section; creates nothing."""
        tracking = config.tracking if isinstance(config, Config) else config
        uri = tracking.tracking_uri
        local = Path(uri[len(_SQLITE):]).parent if uri.startswith(_SQLITE) else None
        artifacts = tracking.artifact_location
        if artifacts is None and local is not None:
            artifacts = str(local / "artifacts")
        if artifacts is not None and "://" not in artifacts:
            artifacts = Path(artifacts).resolve().as_uri()
        checkpoints = tracking.checkpoint_dir or (local or home.store_folder()) / "checkpoints"
        return cls(uri, artifacts, Path(checkpoints).resolve())

    @classmethod
    def of(cls, tracking_uri: str | None = None) -> "Store":
        """The store of ``tracking_uri`` (None: the default, ``$MLFLOW_TRACKING_URI`` else the
        home's, `mcgru.platform.home`); creates nothing."""
        return cls.from_config(TrackingConfig(**({"tracking_uri": tracking_uri} if tracking_uri else {})))

    @property
    def database(self) -> Path | None:
        """The SQLite file of a local store (None for a server or another database)."""
        return Path(self.tracking_uri[len(_SQLITE):]) if self.tracking_uri.startswith(_SQLITE) else None

    def client(self) -> MlflowClient:
        """A client of the store, creating a new local store first, or checking first that a
        server accepts this process's credentials (`check_access`; use it to write)."""
        create_store(self.tracking_uri)
        check_access(self.tracking_uri)
        return MlflowClient(self.tracking_uri)

    def find_run(self, run_id: str) -> mlflow.entities.Run:
        """Run `run_id` of the store, creating nothing (a missing local store is not made).

        Raises:
            ValueError: no such store or no such run, naming the store searched.
        """
        uri = masking.masked(self.tracking_uri)
        if self.database is not None and not self.database.is_file():
            raise ValueError(f"no run {run_id!r} in {uri}: no MLflow store is there (the home "
                             f"is {home.root()}; set {home.HOME_ENV} or give the tracking URI)")
        try:
            return MlflowClient(self.tracking_uri).get_run(run_id)
        except MlflowException as err:
            raise ValueError(refusal(err, self.tracking_uri) or f"no run {run_id!r} in {uri}") from None

    def experiment_id(self, name: str) -> str:
        """Id of experiment `name`, created with artifacts under `<artifact_root>/<name>`; given
        the tags of `experiment_tags` that it lacks (experiments of an older mcgru too).

        Raises:
            ValueError: a tracking server refused (`refusal`).
        """
        with server_access(self.tracking_uri):
            return self._experiment_id(name)

    def _experiment_id(self, name: str) -> str:
        client = self.client()
        experiment = client.get_experiment_by_name(name)
        if experiment is None:
            location = f"{self.artifact_root}/{name}" if self.artifact_root else None
            experiment_id = client.create_experiment(name, artifact_location=location)
            tags = {}
        else:
            experiment_id, tags = experiment.experiment_id, experiment.tags
            if experiment.lifecycle_stage == "deleted":
                client.restore_experiment(experiment_id)
        for key, value in experiment_tags(name, experiment_id).items():
            if key not in tags:  # a user's own description is kept
                client.set_experiment_tag(experiment_id, key, value)
        return experiment_id


def experiment_tags(name: str, experiment_id: str) -> dict[str, str]:
    """The UI's model-training kind, the description of experiment `name` and the shared view
    of its run list with metric columns (`mcgru.tracking.descriptions`)."""
    return {descriptions.EXPERIMENT_KIND_TAG: descriptions.MODEL_TRAINING,
            descriptions.NOTE_TAG: descriptions.experiment(name, experiment_id),
            descriptions.SHARED_VIEW_PREFIX + descriptions.RUNS_VIEW_KEY: descriptions.runs_view()}


def git_commit() -> str:
    """The commit of the checkout mcgru runs from ("unknown" outside a git checkout)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent,
                              capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_name(config: Config) -> str:
    """`<case>-<model>-<UTC time>`, e.g. `column-mcgru-20250101-120000`."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    return f"{config.case}-{config.model.name}-{now}"


def open_run(store: Store, config: Config, *, name: str | None = None,
             parent_run_id: str | None = None, extra_tags: dict | None = None, token: str | None = None) -> str:
    """Create the run of one training (a child of `parent_run_id` if given), log the whole
    flattened config as params and the resolved config as `config.yaml`, credentials masked in
    both and in the tags (`mcgru.platform.masking`); returns the run id.

    Safe to call again after a failure with the same ``token`` (any unique string, tag
    `TAG_OPEN_TOKEN`): the run that an earlier call created is completed, not made twice (a
    server that dies after creating the run and before answering)."""
    client = store.client()
    experiment_id = store.experiment_id(config.tracking.experiment)
    tags = {MLFLOW_RUN_NAME: name or run_name(config), "case": config.case,
            "model": config.model.name, "preset": config.data.preset,
            "git_commit": git_commit(), descriptions.RUN_TYPE_TAG: "train",
            descriptions.NOTE_TAG: descriptions.training_run(config, parent_run_id=parent_run_id),
            **(extra_tags or {})}
    tags[MLFLOW_GIT_COMMIT] = tags["git_commit"]
    if parent_run_id is not None:
        tags[MLFLOW_PARENT_RUN_ID] = parent_run_id
    tags = {key: masking.masked(str(value)) for key, value in tags.items()}
    earlier = []
    if token is not None:
        tags[TAG_OPEN_TOKEN] = token
        earlier = client.search_runs([experiment_id], f"tags.`{TAG_OPEN_TOKEN}` = '{token}'", max_results=1)
    with server_access(store.tracking_uri):  # a user who may not write there
        run = earlier[0] if earlier else client.create_run(experiment_id, tags=tags, run_name=tags[MLFLOW_RUN_NAME])
    run_id = run.info.run_id
    params = [mlflow.entities.Param(k, str(v)) for k, v in config.flat().items()]
    for start in range(0, len(params), 100):
        client.log_batch(run_id, params=params[start:start + 100])
    log_yaml(client, run_id, config.public_dict(), CONFIG_ARTIFACT)
    return run_id


def log_yaml(client: MlflowClient, run_id: str, content: dict, artifact_file: str) -> None:
    client.log_text(run_id, yaml.safe_dump(content, sort_keys=False), artifact_file)


def log_metrics(client: MlflowClient, run_id: str, metrics: dict[str, float], step: int = 0):
    client.log_batch(run_id, metrics=[
        mlflow.entities.Metric(k, float(v), int(datetime.datetime.now().timestamp() * 1000), step)
        for k, v in metrics.items()])


def log_evaluation(client: MlflowClient, run_id: str, evaluation: Evaluation,
                   structures: list[dict], *, folder: str = "test", predictions: bool = False,
                   records: list[dict] | None = None) -> None:
    """Metrics, per-subset table (CSV + MLflow table), MAE ranking, time histories of the best,
    median and worst subsets and the CI histogram, under artifact folder `folder`; with
    ``predictions`` also `PREDICTIONS_ARTIFACT` (`save_predictions`). ``records``
    (`dm.record_table`) name the records in the figures."""
    log_metrics(client, run_id, evaluation.metrics)
    log_evaluation_artifacts(client, run_id, evaluation, structures, folder=folder, predictions=predictions,
                             records=records)


def log_evaluation_artifacts(client: MlflowClient, run_id: str, evaluation: Evaluation,
                             structures: list[dict], *, folder: str = "test", predictions: bool = False,
                             records: list[dict] | None = None) -> None:
    """The artifacts of `log_evaluation`, without its metrics."""
    table = reports.subset_table(evaluation, structures)
    client.log_table(run_id, data=table, artifact_file=f"{folder}/subsets.json")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        table.to_csv(tmp / "subsets.csv", index=False)
        if predictions:
            save_predictions(evaluation, tmp / Path(PREDICTIONS_ARTIFACT).name)
        reports.plot_mae_ranking(table, tmp / "mae_ranking.png", signature=evaluation.signature)
        reports.plot_time_histories(evaluation, table, tmp / "time_histories.png", records=records)
        reports.plot_ci_histogram({"CI": evaluation.ci}, tmp / "ci_histogram.png")
        client.log_artifacts(run_id, str(tmp), folder)


def save_predictions(evaluation: Evaluation, path: Path) -> Path:
    """The test predictions, compressed: ``prediction`` [N, T, R] float32 (every step, in the
    units of the ``responses`` [R] named), and per sample ``structure_id``, ``record_id``, ``pga``
    (g), ``valid_steps``; with calibrated bands also ``lower``, ``upper`` [N, T, R] float32, the
    out-of-range score ``novelty`` [N] and the band's ``level``."""
    bands = {} if evaluation.lower is None else {
        "lower": evaluation.lower.astype(np.float32), "upper": evaluation.upper.astype(np.float32),
        "novelty": evaluation.novelty, "level": np.array(evaluation.level)}
    np.savez_compressed(path, prediction=evaluation.prediction.astype(np.float32),
                        responses=np.array(evaluation.signature.response_names),
                        structure_id=evaluation.structure_id, record_id=evaluation.record_id,
                        pga=evaluation.pga, valid_steps=evaluation.valid_steps, **bands)
    return path


def delete_artifacts(client: MlflowClient, run_id: str, folder: str) -> bool:
    """Delete a run's artifact folder (before logging it anew: MLflow's `log_table` appends to an
    existing table); returns whether there was one. The client's store resolves a server's
    ``mlflow-artifacts:`` URI (never MLflow's global tracking URI, which another caller may have
    set to another store)."""
    if not client.list_artifacts(run_id, folder):
        return False
    from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

    repository = get_artifact_repository(client.get_run(run_id).info.artifact_uri, tracking_uri=client.tracking_uri)
    repository.delete_artifacts(folder)
    return True


def download(store: Store, run_id: str, artifact_path: str) -> Path:
    """Local path of a run's artifact, to read (never to write): in a store whose artifacts are
    local files (the default) the stored file itself, nothing copied; else a copy in this
    process's temporary folder (`_downloads`), removed when the process exits.

    Raises:
        ValueError: no such run in the store (naming the store), or the run has no such artifact.
    """
    artifact_uri = store.find_run(run_id).info.artifact_uri
    try:
        if urllib.parse.urlparse(artifact_uri).scheme in ("", "file"):
            path = Path(local_file_uri_to_path(artifact_uri)) / artifact_path
            if not path.exists():
                raise FileNotFoundError(f"no such file {path}")
            return path
        return Path(mlflow.artifacts.download_artifacts(
            run_id=run_id, artifact_path=artifact_path, tracking_uri=store.tracking_uri,
            dst_path=tempfile.mkdtemp(dir=_downloads().name)))
    except (MlflowException, OSError) as err:
        raise ValueError(masking.masked(f"cannot read {artifact_path!r} of run {run_id!r} in "
                                        f"{store.tracking_uri}: {err}")) from None


@functools.cache
def _downloads() -> tempfile.TemporaryDirectory:
    """This process's folder of downloaded artifacts (`$TMPDIR/mcgru-downloads-*`), removed at exit."""
    folder = tempfile.TemporaryDirectory(prefix="mcgru-downloads-")
    atexit.register(folder.cleanup)
    return folder


def checkpoint_source(source: str, tracking_uri: str | None) -> tuple[Path, str | None, object]:
    """(local checkpoint path, run id or None, `Store`) of a checkpoint file or a
    run id of the store `tracking_uri` (None: the default store, `mcgru.platform.home`). The path is to
    read only (`download`); a run id that is not in the store creates nothing.

    Raises:
        ValueError: neither a checkpoint file nor a run of the store (naming the store searched).
    """
    store = Store.of(tracking_uri)
    if Path(source).is_file():
        return Path(source), None, store
    if Path(source).is_dir():
        raise ValueError(f"{source} is a directory, not a checkpoint file or a run id")
    try:
        store.find_run(source)
    except ValueError as err:
        raise ValueError(f"{source}: no such checkpoint file, and {err}") from None
    return download(store, source, CHECKPOINT_ARTIFACT), source, store


def run_config(store: Store, run_id: str) -> Config:
    """The resolved config a run was trained with (validated), its tracking URI that of
    ``store``: the logged one has its credentials masked (`Config.public_dict`), the store it was
    read from is where the run is."""
    config = validate(yaml.safe_load(download(store, run_id, CONFIG_ARTIFACT).read_text()))
    config.tracking.tracking_uri = store.tracking_uri
    return config
