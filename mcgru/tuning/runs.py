"""The study's MLflow runs: a parent per study and tracking store, a child per trial with its
Optuna state and rung, the best trial's checkpoint kept."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path
from typing import Any

import optuna
from mlflow.exceptions import MlflowException
from optuna.trial import TrialState

from mcgru import tracking
from mcgru.config import Config, TrackingConfig
from mcgru.platform import masking
from mcgru.tracking import descriptions

PARENT_RUNS_ATTR = "mlflow_parent_runs"
_log = logging.getLogger("mcgru.tuning")


def trial_run_name(study_name: str, number: int) -> str:
    return f"{study_name}-trial-{number}"


RUN_STATUS = {"COMPLETE": "FINISHED", "FAIL": "FAILED"}


def tag_child_run(
    job, number: int, params: dict[str, Any], state: str, error: str | None,
    value: float | None, *, rung: int | None = None, epochs: int | None = None,
) -> str:
    """Give trial `number`'s child run its Optuna state and rung (tags `optuna.rung`,
    `optuna.epochs`; the run that `train` started, or a new one when the trial failed before
    that) and remove its local Lightning checkpoint folder; returns the run's id."""
    tracking_section = TrackingConfig(**job.config["tracking"])
    store = tracking.Store.from_config(tracking_section)
    client = store.client()
    experiment_id = store.experiment_id(tracking_section.experiment)
    run_name = trial_run_name(job.study_name, number)
    runs = client.search_runs(
        [experiment_id],
        filter_string=(
            f"tags.mlflow.parentRunId = '{job.parent_run_id}' "
            f"and tags.mlflow.runName = '{run_name}'"
        ),
    )
    if runs:
        run_id = runs[0].info.run_id
        folder = runs[0].data.tags.get(tracking.TAG_CHECKPOINT_DIR)
        if folder:
            shutil.rmtree(folder, ignore_errors=True)
    else:
        note = (f"Trial {number} of study `{job.study_name}`: it ended ({state}) before its "
                "training opened a run" + (" (the reason: tag `optuna.error`)." if error else "."))
        run_id = client.create_run(experiment_id, run_name=run_name, tags={
            "mlflow.parentRunId": job.parent_run_id, descriptions.RUN_TYPE_TAG: "train",
            descriptions.NOTE_TAG: note,
        }).info.run_id
        for key, param in params.items():
            client.log_param(run_id, key, param)
    client.set_tag(run_id, "optuna.study", job.study_name)
    client.set_tag(run_id, "optuna.trial", str(number))
    client.set_tag(run_id, "optuna.state", state)
    if rung is not None:
        client.set_tag(run_id, "optuna.rung", str(rung))
        client.set_tag(run_id, "optuna.epochs", str(epochs))
    if error is not None:
        client.set_tag(run_id, "optuna.error", error[:5000])
    if value is not None:
        client.log_metric(run_id, "optuna.value", value)
    client.set_terminated(run_id, status=RUN_STATUS[state])
    return run_id


def mark_stale_trial(job, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
    """Optuna's callback for a trial it marked FAIL because its heartbeat stopped (its process
    was killed or its machine lost): its MLflow child run becomes FAILED, with the reason."""
    worker = trial.user_attrs.get("worker", "its worker")
    error = (f"no heartbeat from {worker} within the grace period: its process was killed or "
             "its machine lost")
    try:
        rung = trial.user_attrs.get("rung")
        tag_child_run(job, trial.number, dict(trial.params), "FAIL", error, None, rung=rung,
                      epochs=None if rung is None else job.rung_epochs[rung])
    except Exception as err:  # the study goes on; the run stays as it was
        _log.warning("could not mark the MLflow run of stale trial %d: %s", trial.number, err)


def parent_run(study: optuna.Study, storage, config: Config, tags: dict[str, str]) -> str:
    """The study's MLflow parent run in this config's tracking store: the one recorded on the
    study (user attribute `PARENT_RUNS_ATTR`: tracking URI, credentials masked -> run id), else a new one, made
    under the study's "parent" lock of `storage` (a `StudyStorage`), so processes started
    together on several machines share one parent."""
    with storage.lock(storage.get_study_id_from_name(study.study_name), "parent"):
        return _parent_run(study, config, tags)


def _parent_run(study: optuna.Study, config: Config, tags: dict[str, str]) -> str:
    store = tracking.Store.from_config(config)
    client = store.client()
    parents = dict(study.user_attrs.get(PARENT_RUNS_ATTR, {}))
    key = masking.masked(store.tracking_uri)  # the study's attributes are readable by all its users
    run_id = parents.get(key)
    if run_id is not None:
        try:
            if client.get_run(run_id).info.lifecycle_stage == "active":
                client.update_run(run_id, status="RUNNING")
                return run_id
        except MlflowException as err:  # the store was replaced: start a new parent
            _log.warning("parent run %s not found (%s): starting a new one", run_id, err)
    experiment_id = store.experiment_id(config.tracking.experiment)
    with tracking.server_access(store.tracking_uri):  # a user who may not write there
        run_id = client.create_run(experiment_id, run_name=f"study-{study.study_name}", tags=tags).info.run_id
    study.set_user_attr(PARENT_RUNS_ATTR, {**parents, key: run_id})
    return run_id


def keep_best_checkpoint(study: optuna.Study, best: optuna.trial.FrozenTrial, client) -> None:
    """Delete the `checkpoint/` artifacts of every completed trial's run but `best`'s."""
    folder = Path(tracking.CHECKPOINT_ARTIFACT).parent.as_posix()
    for trial in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        run_id = trial.user_attrs.get("mlflow_run_id")
        if trial.number != best.number and run_id is not None:
            tracking.delete_artifacts(client, run_id, folder)


def study_tags(study: optuna.Study, storage: str) -> dict[str, str]:
    attrs = study.user_attrs
    return {
        "case": attrs["case"], "model": attrs["model"], "preset": attrs["preset"],
        "optuna.study": study.study_name, "optuna.storage": masking.masked(storage),
        "optuna.metric": attrs["metric"], "optuna.direction": study.direction.name.lower(),
        descriptions.RUN_TYPE_TAG: "study",
        descriptions.NOTE_TAG: descriptions.study_run(
            attrs["case"], attrs["model"], attrs["preset"], study.study_name, attrs["metric"],
            study.direction.name.lower()),
    }
