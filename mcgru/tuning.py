"""Optuna studies over `tuning/search_space.yaml`: pick the network size per case and model.

The objective is `mcgru.training.train`, the function `mcgru train` calls, with the trial's
parameters applied as config overrides; it returns the validation metric (`val/loss`, the best
epoch's value, by default). TPE samples; a median or Hyperband pruner stops poor trials, fed once
per epoch by optuna-integration's Lightning pruning callback.

Studies live in an Optuna RDB storage: an SQLite file under `mlruns/` by default, or any
SQLAlchemy URL (PostgreSQL) that workers on several machines share (Optuna's distributed mode).
`workers` processes on this machine draw from one pool of `n_trials` tickets, so one call adds
exactly `n_trials` trials; calling again with the same study name adds more. A trial that raises
is recorded FAIL, its error in the trial's user attribute `error`, and the study goes on.

MLflow: one parent run per study (tags case, model, study, storage) and one child run per trial
(its config params and per-epoch metrics from `train`, tags `optuna.state` COMPLETE | PRUNED |
FAIL and `optuna.error`, metric `optuna.value`); the study's plots are artifacts of the parent.
Checkpoints: every trial's run logs the portable checkpoint as `train` does; when a call ends,
only the study's best trial keeps it (the other runs' `checkpoint/` artifacts are deleted), and
each trial's local Lightning checkpoint folder is removed when the trial ends (trials are not
resumed; the study is).
"""

from __future__ import annotations

import collections
import contextlib
import copy
import datetime
import logging
import multiprocessing
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import optuna
import pandas as pd
import torch
import yaml
from mlflow.exceptions import MlflowException
from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository
from optuna.distributions import (
    BaseDistribution,
    CategoricalDistribution,
    FloatDistribution,
    IntDistribution,
)
from optuna.trial import TrialState
from optuna.visualization import matplotlib as optuna_plots
from optuna_integration import PyTorchLightningPruningCallback
from sqlalchemy.engine import make_url

from mcgru import locking, resources, tracking, training
DEFAULT_STORAGE = "sqlite:///mlruns/optuna.db"
PRUNERS = ("median", "hyperband", "none")
DIRECTIONS = ("minimize", "maximize")
PARAMETER_TYPES = ("int", "float", "categorical")
PARENT_RUNS_ATTR = "mlflow_parent_runs"

_log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- search space


@dataclass(frozen=True)
class SearchSpace:
    """One model's search space and study settings, read from the search-space YAML."""

    model: str
    parameters: dict[str, BaseDistribution]  # training-config key -> Optuna distribution
    metric: str
    direction: str
    seed: int
    n_startup_trials: int
    pruner: dict[str, Any]
    source: str  # the YAML text it came from (logged with the study)


def _distribution(key: str, spec: Any) -> BaseDistribution:
    if not isinstance(spec, dict) or spec.get("type") not in PARAMETER_TYPES:
        raise ValueError(
            f"search space parameter {key!r}: needs a mapping with 'type' one of "
            f"{PARAMETER_TYPES}, got {spec!r}"
        )
    kind = spec["type"]
    options = {k: v for k, v in spec.items() if k != "type"}
    allowed = {"int": {"low", "high", "log", "step"}, "float": {"low", "high", "log", "step"},
               "categorical": {"choices"}}[kind]
    unknown = set(options) - allowed
    if unknown:
        raise ValueError(
            f"search space parameter {key!r}: unknown option(s) {sorted(unknown)} for type "
            f"{kind!r}; valid: {sorted(allowed)}"
        )
    try:
        if kind == "int":
            return IntDistribution(**options)
        if kind == "float":
            return FloatDistribution(**options)
        return CategoricalDistribution(options["choices"])
    except (TypeError, ValueError, KeyError) as err:
        raise ValueError(f"search space parameter {key!r}: {err}") from err


def _merge(base: dict, update: dict) -> dict:
    merged = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def load_search_space(model: str, path: str | Path | None = None) -> SearchSpace:
    """Read `model`'s section of a search-space YAML (default `tuning/search_space.yaml`).

    Raises `ValueError` naming the bad entry and the valid choices.
    """
    path = Path(path) if path is not None else resources.config_path("search_space.yaml")
    if not path.is_file():
        raise ValueError(f"search space file {str(path)!r} does not exist")
    text = path.read_text()
    document = yaml.safe_load(text) or {}
    if not isinstance(document, dict) or not isinstance(document.get("models"), dict):
        raise ValueError(f"search space {str(path)!r} must be a mapping with a 'models' section")
    models = document["models"]
    if model not in models:
        raise ValueError(
            f"model {model!r} has no section in search space {str(path)!r}; "
            f"valid: {sorted(models)}"
        )
    settings = _merge(document.get("defaults") or {}, models[model] or {})
    unknown = set(settings) - {"objective", "sampler", "pruner", "parameters"}
    if unknown:
        raise ValueError(
            f"search space {str(path)!r}: unknown section(s) {sorted(unknown)}; "
            "valid: ['objective', 'parameters', 'pruner', 'sampler']"
        )
    parameters = {k: _distribution(k, v) for k, v in (settings.get("parameters") or {}).items()}
    if not parameters:
        raise ValueError(f"search space {str(path)!r}: model {model!r} has no parameters")
    objective = settings.get("objective") or {}
    direction = objective.get("direction", "minimize")
    if direction not in DIRECTIONS:
        raise ValueError(f"objective.direction {direction!r}; valid: {list(DIRECTIONS)}")
    pruner = dict(settings.get("pruner") or {"name": "none"})
    if pruner.get("name") not in PRUNERS:
        raise ValueError(f"pruner.name {pruner.get('name')!r}; valid: {list(PRUNERS)}")
    sampler = settings.get("sampler") or {}
    return SearchSpace(
        model=model,
        parameters=parameters,
        metric=objective.get("metric", "val/loss"),
        direction=direction,
        seed=int(sampler.get("seed", 0)),
        n_startup_trials=int(sampler.get("n_startup_trials", 10)),
        pruner=pruner,
        source=text,
    )


def _suggest(trial: optuna.Trial, key: str, distribution: BaseDistribution) -> Any:
    if isinstance(distribution, IntDistribution):
        return trial.suggest_int(
            key, distribution.low, distribution.high, step=distribution.step, log=distribution.log
        )
    if isinstance(distribution, FloatDistribution):
        return trial.suggest_float(
            key, distribution.low, distribution.high, step=distribution.step, log=distribution.log
        )
    return trial.suggest_categorical(key, distribution.choices)


def _make_pruner(settings: dict[str, Any], max_epochs: int) -> optuna.pruners.BasePruner:
    options = {k: v for k, v in settings.items() if k != "name"}
    try:
        if settings["name"] == "median":
            return optuna.pruners.MedianPruner(**options)
        if settings["name"] == "hyperband":
            return optuna.pruners.HyperbandPruner(
                **{"min_resource": 1, "max_resource": max_epochs, **options}
            )
    except TypeError as err:
        raise ValueError(f"pruner {settings['name']!r}: {err}") from err
    return optuna.pruners.NopPruner()


# --------------------------------------------------------------------------- storage, study


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """Optuna RDB storage for `url`; SQLite files wait up to 30 s for a lock held by a worker.

    A SQLite file is opened (its tables created when new) under the lock `<db>.lock`, so
    processes started together against a new storage do not race creating its tables.
    Trials send a heartbeat, so one whose process died is marked FAIL by the next worker.
    """
    engine_kwargs: dict[str, Any] = {}
    lock = contextlib.nullcontext()
    if url.startswith("sqlite:///"):
        db = Path(url.removeprefix("sqlite:///"))
        db.parent.mkdir(parents=True, exist_ok=True)
        engine_kwargs = {"connect_args": {"timeout": 30}}
        lock = locking.exclusive(
            db.with_name(db.name + ".lock"), f"the creation of the Optuna storage {db}",
            level=logging.INFO,
        )
    with lock, warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RDBStorage(
            url, engine_kwargs=engine_kwargs, heartbeat_interval=60, grace_period=180
        )


def _public_url(url: str) -> str:
    """`url` with any password masked (it goes into MLflow tags and printouts)."""
    return make_url(url).render_as_string(hide_password=True)


def default_study_name(case: str, model: str, preset: str) -> str:
    return f"{case}-{model}-{preset}"


def load_study(study_name: str, storage: str = DEFAULT_STORAGE) -> optuna.Study:
    """An existing study; `ValueError` listing the storage's studies when there is none."""
    backend = open_storage(storage)
    names = optuna.get_all_study_names(backend)
    if study_name not in names:
        raise ValueError(
            f"no study {study_name!r} in storage {_public_url(storage)!r}; existing: {names}"
        )
    return optuna.load_study(study_name=study_name, storage=backend)


# --------------------------------------------------------------------------- objective


@dataclass(frozen=True)
class _Job:
    """What a worker process needs (plain, picklable values)."""

    case: str
    model: str
    preset: str
    overrides: tuple[str, ...]
    search_space: str
    study_name: str
    storage: str
    config: dict[str, Any]  # the trials' base config (load_config with `overrides`)
    parent_run_id: str
    threads: int  # torch threads per worker


def _config_value(value: Any) -> str:
    """`value` as the text of a `key=value` override (YAML, so floats stay floats)."""
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def _trial_run_name(study_name: str, number: int) -> str:
    return f"{study_name}-trial-{number}"


class _Objective:
    """Train one trial's config and return the study's metric; tag its MLflow child run."""

    def __init__(self, job: _Job, space: SearchSpace):
        self.job = job
        self.space = space

    def __call__(self, trial: optuna.Trial) -> float:
        job, space = self.job, self.space
        run_name = _trial_run_name(job.study_name, trial.number)
        params = {key: _suggest(trial, key, dist) for key, dist in space.parameters.items()}
        overrides = job.overrides + tuple(f"{k}={_config_value(v)}" for k, v in params.items())
        state, error, value = "FAIL", None, None
        try:
            config = training.load_config(job.case, job.model, job.preset, overrides)
            metrics = training.train(
                config,
                extra_callbacks=[PyTorchLightningPruningCallback(trial, monitor=space.metric)],
                parent_run_id=job.parent_run_id,
                run_name=run_name,
            )
            if space.metric not in metrics:
                raise ValueError(
                    f"train() returned no metric {space.metric!r}; it returned {sorted(metrics)}"
                )
            value = float(metrics[space.metric])
            if not np.isfinite(value):
                raise ValueError(f"{space.metric} is {value}")
            state = "COMPLETE"
            return value
        except optuna.TrialPruned:
            state = "PRUNED"
            raise
        except Exception as err:
            error = f"{type(err).__name__}: {err}"
            trial.set_user_attr("error", error)
            raise
        finally:
            run_id = _tag_child_run(job, trial.number, params, state, error, value)
            trial.set_user_attr("mlflow_run_id", run_id)


# --------------------------------------------------------------------------- MLflow


_RUN_STATUS = {"COMPLETE": "FINISHED", "PRUNED": "KILLED", "FAIL": "FAILED"}


def _tag_child_run(
    job: _Job, number: int, params: dict[str, Any], state: str, error: str | None,
    value: float | None,
) -> str:
    """Give trial `number`'s child run its Optuna state (the run that `train` started, or a new
    one when the trial failed before that) and remove its local Lightning checkpoint folder;
    returns the run's id."""
    store = tracking.Store.from_config(job.config)
    client = store.client()
    experiment_id = store.experiment_id(job.config["tracking"]["experiment"])
    run_name = _trial_run_name(job.study_name, number)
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
        run_id = client.create_run(
            experiment_id, run_name=run_name, tags={"mlflow.parentRunId": job.parent_run_id}
        ).info.run_id
        for key, param in params.items():
            client.log_param(run_id, key, param)
    client.set_tag(run_id, "optuna.study", job.study_name)
    client.set_tag(run_id, "optuna.trial", str(number))
    client.set_tag(run_id, "optuna.state", state)
    if error is not None:
        client.set_tag(run_id, "optuna.error", error[:5000])
    if value is not None:
        client.log_metric(run_id, "optuna.value", value)
    client.set_terminated(run_id, status=_RUN_STATUS[state])
    return run_id


def _parent_run(study: optuna.Study, config: dict[str, Any], tags: dict[str, str]) -> str:
    """The study's MLflow parent run in this config's tracking store: the one recorded on the
    study (user attribute `PARENT_RUNS_ATTR`: tracking URI -> run id), else a new one."""
    store = tracking.Store.from_config(config)
    client = store.client()
    parents = dict(study.user_attrs.get(PARENT_RUNS_ATTR, {}))
    run_id = parents.get(store.tracking_uri)
    if run_id is not None:
        try:
            if client.get_run(run_id).info.lifecycle_stage == "active":
                client.update_run(run_id, status="RUNNING")
                return run_id
        except MlflowException as err:  # the store was replaced: start a new parent
            _log.warning("parent run %s not found (%s): starting a new one", run_id, err)
    run_id = client.create_run(
        store.experiment_id(config["tracking"]["experiment"]),
        run_name=f"study-{study.study_name}", tags=tags,
    ).info.run_id
    study.set_user_attr(PARENT_RUNS_ATTR, {**parents, store.tracking_uri: run_id})
    return run_id


def _log_plots(study: optuna.Study, client, run_id: str) -> list[str]:
    """Optimisation history, parameter importances, parallel coordinates as PNG artifacts.

    Returns the artifact paths logged; a plot the study cannot support yet is skipped.
    """
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    varying = [
        name for name in {n for t in complete for n in t.params}
        if len({repr(t.params.get(name)) for t in complete}) > 1
    ]
    plots = {}
    if complete:
        plots["optimization_history"] = optuna_plots.plot_optimization_history
    if len(complete) >= 2 and varying:
        plots["param_importances"] = optuna_plots.plot_param_importances
        plots["parallel_coordinate"] = optuna_plots.plot_parallel_coordinate
    else:
        _log.info("importance and parallel-coordinate plots need 2 completed trials that differ")
    logged = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        for name, plot in plots.items():
            axes = plot(study)
            figure = np.ravel(axes)[0].figure
            figure.set_size_inches(9, 5.5)
            figure.tight_layout()
            client.log_figure(run_id, figure, f"plots/{name}.png")
            plt.close(figure)
            logged.append(f"plots/{name}.png")
    return logged


def _keep_best_checkpoint(study: optuna.Study, client) -> None:
    """Delete the `checkpoint/` artifacts of every completed trial's run but the best one's."""
    best = _best_trial(study)
    folder = Path(tracking.CHECKPOINT_ARTIFACT).parent.as_posix()
    for trial in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        run_id = trial.user_attrs.get("mlflow_run_id")
        if trial.number == best.number or run_id is None or not client.list_artifacts(
            run_id, folder
        ):
            continue
        artifact_uri = client.get_run(run_id).info.artifact_uri
        get_artifact_repository(artifact_uri).delete_artifacts(folder)


def _best_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        return None
    return study.best_trial


def _study_tags(study: optuna.Study, storage: str) -> dict[str, str]:
    attrs = study.user_attrs
    return {
        "case": attrs["case"], "model": attrs["model"], "preset": attrs["preset"],
        "optuna.study": study.study_name, "optuna.storage": _public_url(storage),
        "optuna.metric": attrs["metric"], "optuna.direction": study.direction.name.lower(),
    }


# --------------------------------------------------------------------------- workers, study


def worker_seeds(seed: int, n_existing: int, workers: int) -> list[int]:
    """TPE seeds of one call's workers: reproducible from the search space's `seed` and the
    number of trials already in the study, distinct per worker and per call (so a resumed
    study does not replay the random start of the call before)."""
    return [
        int(np.random.SeedSequence([seed, n_existing, index]).generate_state(1)[0])
        for index in range(workers)
    ]


def _take_ticket(tickets) -> bool:
    with tickets.get_lock():
        if tickets.value <= 0:
            return False
        tickets.value -= 1
        return True


def _worker(job: _Job, seed: int, tickets) -> None:
    """Run trials of `job`'s study, one per ticket taken from the shared pool `tickets`."""
    torch.set_num_threads(job.threads)
    space = load_search_space(job.model, job.search_space)
    study = optuna.load_study(
        study_name=job.study_name,
        storage=open_storage(job.storage),
        sampler=optuna.samplers.TPESampler(seed=seed, n_startup_trials=space.n_startup_trials),
        pruner=_make_pruner(space.pruner, job.config["trainer"]["max_epochs"]),
    )
    objective = _Objective(job, space)
    while _take_ticket(tickets):
        study.optimize(objective, n_trials=1, catch=(Exception,), gc_after_trial=True)


def _run_workers(job: _Job, seeds: list[int], tickets, context) -> list[str]:
    """One worker per seed (in this process when there is one); returns crashed workers' names."""
    if len(seeds) == 1:
        _worker(job, seeds[0], tickets)
        return []
    processes = [
        context.Process(target=_worker, args=(job, seed, tickets), name=f"mcgru-tune-{i}")
        for i, seed in enumerate(seeds)
    ]
    for process in processes:
        process.start()
    for process in processes:
        process.join()
    crashed = [p.name for p in processes if p.exitcode != 0]
    if crashed:
        _log.error("worker(s) %s exited with an error; see their output above", crashed)
    return crashed


@dataclass(frozen=True)
class StudyResult:
    """What one `tune` call leaves behind."""

    study_name: str
    storage: str  # password masked
    parent_run_id: str
    n_trials: int  # trials in the study after this call, all states
    states: dict[str, int]  # state name -> number of trials
    best_value: float | None
    best_params: dict[str, Any] | None
    tuned_path: Path | None
    plots: list[str]
    crashed_workers: list[str]  # names of worker processes that died (not trials that failed)


def _has_key(config: dict, dotted: str) -> bool:
    node: Any = config
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def tune(
    case: str,
    model: str,
    *,
    n_trials: int,
    workers: int = 1,
    preset: str = "paper",
    storage: str = DEFAULT_STORAGE,
    study_name: str | None = None,
    overrides: tuple[str, ...] | list[str] = (),
    search_space: str | Path | None = None,
    tuned_dir: str | Path | None = None,
) -> StudyResult:
    """Add `n_trials` trials to the study `study_name` (default `<case>-<model>-<preset>`),
    run by `workers` processes on this machine, then log plots and the best checkpoint and
    write the best parameters to `<tuned_dir>/<case>-<model>.yaml` (default `configs/tuned`).

    `overrides` ("key=value") apply to every trial's config before the trial's parameters.
    Raises `ValueError` for bad arguments, before any training.
    """
    if int(n_trials) < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    overrides = tuple(overrides)
    space = load_search_space(model, search_space)
    config = training.load_config(case, model, preset, overrides)
    if config["trainer"]["devices"] != 1 or config["trainer"]["strategy"] != "auto":
        raise ValueError(
            "tuning trains each trial on one device (trainer.devices=1, trainer.strategy=auto); "
            f"got devices={config['trainer']['devices']!r}, "
            f"strategy={config['trainer']['strategy']!r}: run trials side by side with --workers"
        )
    _make_pruner(space.pruner, config["trainer"]["max_epochs"])  # bad pruner options: ValueError
    missing = [key for key in space.parameters if not _has_key(config, key)]
    if missing:
        raise ValueError(f"search space parameter(s) {missing} are not training-config keys")
    study_name = study_name or default_study_name(case, model, preset)
    if not study_name or set(study_name) & set("'\"\\"):
        raise ValueError(f"study name {study_name!r} must be non-empty, without quotes or '\\'")
    study = optuna.create_study(
        study_name=study_name, storage=open_storage(storage), direction=space.direction,
        load_if_exists=True,
    )
    identity = {"case": case, "model": model, "preset": preset, "metric": space.metric}
    if not study.user_attrs:
        for key, value in identity.items():
            study.set_user_attr(key, value)
    recorded = {key: study.user_attrs.get(key) for key in identity}
    if recorded != identity or study.direction.name.lower() != space.direction:
        raise ValueError(
            f"study {study_name!r} was made for {recorded} ({study.direction.name.lower()}), "
            f"not {identity} ({space.direction}): choose another --study name"
        )
    training.datamodule(config).prepare_data()  # build the dataset once, before the workers
    parent_run_id = _parent_run(study, config, _study_tags(study, storage))
    client = tracking.Store.from_config(config).client()
    client.log_text(parent_run_id, space.source, "search_space.yaml")

    workers = min(int(workers), int(n_trials))
    job = _Job(
        case=case, model=model, preset=preset, overrides=overrides,
        search_space=str(Path(search_space) if search_space else resources.config_path("search_space.yaml")),
        study_name=study_name, storage=storage, config=config, parent_run_id=parent_run_id,
        threads=max(1, torch.get_num_threads() // workers),
    )
    seeds = worker_seeds(space.seed, len(study.trials), workers)
    context = multiprocessing.get_context("spawn")
    tickets = context.Value("i", int(n_trials))
    try:
        crashed = _run_workers(job, seeds, tickets, context)
    except KeyboardInterrupt:
        client.set_terminated(parent_run_id, status="KILLED")
        raise

    study = optuna.load_study(study_name=study_name, storage=open_storage(storage))
    plots = _log_plots(study, client, parent_run_id)
    client.set_tag(parent_run_id, "optuna.n_trials", str(len(study.trials)))
    best = _best_trial(study)
    tuned_path = None
    if best is not None:
        _keep_best_checkpoint(study, client)
        tuned_path = Path(tuned_dir or resources.TUNED_DIR) / f"{case}-{model}.yaml"
        write_tuned_config(study, tuned_path, storage)
        client.log_artifact(parent_run_id, str(tuned_path), "tuned")
        client.log_metric(parent_run_id, "optuna.best_value", best.value)
        client.set_tag(parent_run_id, "optuna.best_trial", str(best.number))
    client.set_terminated(parent_run_id, status="FAILED" if crashed else "FINISHED")
    return StudyResult(
        study_name=study_name, storage=_public_url(storage), parent_run_id=parent_run_id,
        n_trials=len(study.trials), states=_state_counts(study.trials),
        best_value=None if best is None else best.value,
        best_params=None if best is None else dict(best.params),
        tuned_path=tuned_path, plots=plots, crashed_workers=crashed,
    )


# --------------------------------------------------------------------------- results


def _nested(params: dict[str, Any]) -> dict[str, Any]:
    """{"model.hidden_size": 64} -> {"model": {"hidden_size": 64}}."""
    nested: dict[str, Any] = {}
    for key, value in sorted(params.items()):
        node = nested
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def write_tuned_config(study: optuna.Study, path: str | Path, storage: str) -> Path:
    """Write the best trial's parameters as a partial training config (nested YAML), the file
    `load_config(..., tuned=True)` merges over the preset."""
    best = study.best_trial
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    header = (
        f"# Tuned by `mcgru tune`: study {study.study_name!r} ({_public_url(storage)}),\n"
        f"# best of {len(study.trials)} trials: trial {best.number}, "
        f"{study.user_attrs.get('metric', 'value')} = {best.value:.6g}; written {when}.\n"
        "# `mcgru train CASE --model MODEL --tuned` (make train TUNED=1) applies it.\n"
    )
    path.write_text(header + yaml.safe_dump(_nested(best.params), sort_keys=True))
    return path


def _state_counts(trials: list[optuna.trial.FrozenTrial]) -> dict[str, int]:
    return dict(collections.Counter(trial.state.name for trial in trials))


_STATE_ORDER = {"COMPLETE": 0, "PRUNED": 1, "RUNNING": 2, "WAITING": 3, "FAIL": 4}


def summary_table(study_name: str, storage: str = DEFAULT_STORAGE, top: int = 10) -> str:
    """The study's best `top` trials as text: completed ones by value, then pruned, running
    and failed ones; columns trial, state, value, each parameter, duration (s), error."""
    study = load_study(study_name, storage)
    trials = study.get_trials(deepcopy=False)
    sign = 1.0 if study.direction == optuna.study.StudyDirection.MINIMIZE else -1.0
    trials = sorted(
        trials,
        key=lambda t: (_STATE_ORDER[t.state.name],
                       sign * t.value if t.value is not None else 0.0, t.number),
    )
    names = sorted({name for t in trials for name in t.params})
    rows = []
    for trial in trials[:top]:
        duration = trial.duration.total_seconds() if trial.duration is not None else None
        value = trial.value if trial.value is not None else float("nan")
        row = {"trial": trial.number, "state": trial.state.name, "value": value}
        row.update({name.rsplit(".", 1)[-1]: trial.params.get(name) for name in names})
        row["duration_s"] = None if duration is None else round(duration, 1)
        row["error"] = trial.user_attrs.get("error", "")[:80]
        rows.append(row)
    counts = _state_counts(trials)
    metric = study.user_attrs.get("metric", "value")
    head = (
        f"study {study_name!r} ({_public_url(storage)}), {metric} "
        f"({study.direction.name.lower()}): {len(trials)} trials "
        + ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    )
    if not rows:
        return head
    table = pd.DataFrame(rows).to_string(index=False, na_rep="-", float_format="{:.4g}".format)
    return f"{head}\n{table}"
