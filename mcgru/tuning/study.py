"""`tune`: run a study's trials, up to its study-wide budget, by worker processes on this machine."""

from __future__ import annotations

import dataclasses
import functools
import logging
import multiprocessing
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import torch
from optuna.trial import TrialState

from mcgru import resources, tracking, training
from mcgru.tuning.objective import Job, Objective, worker_name
from mcgru.tuning.plots import log_plots
from mcgru.tuning.results import state_counts, write_tuned_config
from mcgru.tuning.runs import best_trial, keep_best_checkpoint, mark_stale_trial, parent_run, study_tags
from mcgru.tuning.space import load_search_space, make_pruner
from mcgru.tuning.storage import (DEFAULT_STORAGE, HEARTBEAT_S, TrialBudgetSpent, default_study_name,
                                  open_storage, public_url)

_log = logging.getLogger("mcgru.tuning")


def worker_seeds(seed: int, n_existing: int, workers: int, process: int = 0) -> list[int]:
    """TPE seeds of one call's workers: reproducible from the search space's `seed`, the
    number of trials already in the study and `process` (`process_key`: calls on several
    machines that start together must not sample the same parameters), distinct per worker
    and per call (so a resumed study does not replay the random start of the call before)."""
    return [
        int(np.random.SeedSequence([seed, n_existing, index, process]).generate_state(1)[0])
        for index in range(workers)
    ]


def process_key() -> int:
    """This process's host and pid as a number (a seed component, a worker's name)."""
    return zlib.crc32(worker_name().encode())


def _open(job: Job, budget: int | None = None):
    """`job`'s storage in this process, its stale trials' runs marked FAILED."""
    return open_storage(job.storage, budget=budget, heartbeat_s=job.heartbeat_s,
                        on_stale=functools.partial(mark_stale_trial, job))


def _worker(job: Job, seed: int) -> None:
    """Run trials of `job`'s study until it holds `job.n_trials` trials (all processes, all
    machines: the storage refuses to create one more, `TrialBudgetSpent`)."""
    torch.set_num_threads(job.threads)
    space = load_search_space(job.model, job.search_space)
    study = optuna.load_study(
        study_name=job.study_name,
        storage=_open(job, budget=job.n_trials),
        sampler=optuna.samplers.TPESampler(seed=seed, n_startup_trials=space.n_startup_trials),
        pruner=make_pruner(space.pruner, job.config["trainer"]["max_epochs"]),  # job.config: plain
    )
    try:
        study.optimize(Objective(job, space), catch=(Exception,), gc_after_trial=True)
    except TrialBudgetSpent as done:
        _log.info("worker %s stops: %s", worker_name(), done)


def _run_workers(job: Job, seeds: list[int], context) -> list[str]:
    """One worker per seed (in this process when there is one); returns crashed workers' names."""
    if len(seeds) == 1:
        _worker(job, seeds[0])
        return []
    processes = [
        context.Process(target=_worker, args=(job, seed), name=f"mcgru-tune-{i}")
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


def _fail_stale_trials(study: optuna.Study) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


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
    heartbeat_s: int = HEARTBEAT_S,
) -> StudyResult:
    """Run trials of the study `study_name` (default `<case>-<model>-<preset>`) by `workers`
    processes on this machine until the study holds `n_trials` trials, counted over every
    process on every machine that shares the storage and over all states; then log plots and
    the best checkpoint and write the best parameters to `<tuned_dir>/<case>-<model>.yaml`
    (default `configs/tuned`). A study that holds `n_trials` already runs none.

    `overrides` ("key=value") apply to every trial's config before the trial's parameters.
    `heartbeat_s`: running trials' heartbeat; one silent for 3 x that is marked FAIL.
    Raises `ValueError` for bad arguments, before any training.
    """
    if int(n_trials) < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if int(heartbeat_s) < 1:
        raise ValueError(f"heartbeat_s must be >= 1, got {heartbeat_s}")
    overrides = tuple(overrides)
    space = load_search_space(model, search_space)
    config = training.load_config(case, model, preset, overrides)
    if config.trainer.devices != 1 or config.trainer.strategy != "auto":
        raise ValueError(
            "tuning trains each trial on one device (trainer.devices=1, trainer.strategy=auto); "
            f"got devices={config.trainer.devices!r}, "
            f"strategy={config.trainer.strategy!r}: run trials side by side with --workers"
        )
    make_pruner(space.pruner, config.trainer.max_epochs)  # bad pruner options: ValueError
    missing = [key for key in space.parameters if key not in config.flat()]
    if missing:
        raise ValueError(f"search space parameter(s) {missing} are not training-config keys")
    study_name = study_name or default_study_name(case, model, preset)
    if not study_name or set(study_name) & set("'\"\\"):
        raise ValueError(f"study name {study_name!r} must be non-empty, without quotes or '\\'")
    backend = open_storage(storage, heartbeat_s=heartbeat_s)
    study = optuna.create_study(
        study_name=study_name, storage=backend, direction=space.direction, load_if_exists=True,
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
    parent_run_id = parent_run(study, backend, config, study_tags(study, storage))
    client = tracking.Store.from_config(config).client()
    client.log_text(parent_run_id, space.source, "search_space.yaml")

    job = Job(
        case=case, model=model, preset=preset, overrides=overrides,
        search_space=str(Path(search_space) if search_space else resources.config_path("search_space.yaml")),
        study_name=study_name, storage=storage, config=config.to_dict(), parent_run_id=parent_run_id,
        threads=1, n_trials=int(n_trials), heartbeat_s=int(heartbeat_s),
    )
    study = optuna.load_study(study_name=study_name, storage=_open(job))
    _fail_stale_trials(study)  # those of a killed process: FAIL now, not when a trial starts
    workers = min(int(workers), max(0, int(n_trials) - len(study.trials)))
    crashed = []
    if workers:
        job = dataclasses.replace(job, threads=max(1, torch.get_num_threads() // workers))
        seeds = worker_seeds(space.seed, len(study.trials), workers, process_key())
        try:
            crashed = _run_workers(job, seeds, multiprocessing.get_context("spawn"))
        except KeyboardInterrupt:
            client.set_terminated(parent_run_id, status="KILLED")
            raise

    study = optuna.load_study(study_name=study_name, storage=_open(job))
    _fail_stale_trials(study)
    plots = log_plots(study, client, parent_run_id)
    client.set_tag(parent_run_id, "optuna.n_trials", str(len(study.trials)))
    best = best_trial(study)
    tuned_path = None
    if best is not None:
        keep_best_checkpoint(study, client)
        tuned_path = Path(tuned_dir or resources.TUNED_DIR) / f"{case}-{model}.yaml"
        write_tuned_config(study, tuned_path, storage)
        client.log_artifact(parent_run_id, str(tuned_path), "tuned")
        client.log_metric(parent_run_id, "optuna.best_value", best.value)
        client.set_tag(parent_run_id, "optuna.best_trial", str(best.number))
    unfinished = study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING))
    if crashed or not unfinished:  # else other processes still run trials under this parent
        client.set_terminated(parent_run_id, status="FAILED" if crashed else "FINISHED")
    return StudyResult(
        study_name=study_name, storage=public_url(storage), parent_run_id=parent_run_id,
        n_trials=len(study.trials), states=state_counts(study.trials),
        best_value=None if best is None else best.value,
        best_params=None if best is None else dict(best.params),
        tuned_path=tuned_path, plots=plots, crashed_workers=crashed,
    )
