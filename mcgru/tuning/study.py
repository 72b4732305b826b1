"""`tune`: run a study's trials, up to its study-wide budgets (trials, time), by worker processes on
this machine."""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import multiprocessing
import time
import warnings
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import torch
from optuna.trial import TrialState

from mcgru import tracking, training
from mcgru.platform import home, masking, resources
from mcgru.tuning.objective import Job, Objective, worker_name
from mcgru.tuning.plots import log_history, log_plots
from mcgru.tuning.results import state_counts, write_tuned_config
from mcgru.tuning.runs import best_trial, keep_best_checkpoint, mark_stale_trial, parent_run, study_tags
from mcgru.tuning.space import load_search_space, make_pruner
from mcgru.tuning.storage import (
    HEARTBEAT_S,
    MIN_TRIAL_S,
    STORAGE_WAIT_S,
    TimeBudget,
    TrialBudgetSpent,
    default_storage,
    default_study_name,
    open_storage,
    share_deadline,
    time_budget_spent,
    utc_text,
)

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


def _open(job: Job, budgets: bool = False):
    """`job`'s storage in this process, its stale trials' runs marked FAILED; with `budgets`,
    one that creates no trial once `job`'s trial or time budget is spent."""
    return open_storage(job.storage, budget=job.n_trials if budgets else None,
                        deadline=job.deadline if budgets else None, min_trial_s=job.min_trial_s,
                        heartbeat_s=job.heartbeat_s, on_stale=functools.partial(mark_stale_trial, job),
                        wait_s=job.storage_wait_s)


def _worker(job: Job, seed: int) -> None:
    """Run trials of `job`'s study until it holds `job.n_trials` trials or less than
    `job.min_trial_s` is left before `job.deadline` (all processes, all machines: the storage
    refuses to create one more, `TrialBudgetSpent`)."""
    torch.set_num_threads(job.threads)
    space = load_search_space(job.model, job.search_space)
    study = optuna.load_study(
        study_name=job.study_name,
        storage=_open(job, budgets=True),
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


def _describe(budget: TimeBudget, timeout_s: float) -> str:
    """One line on the time budget a call found: its own, or the study's it joined."""
    left = budget.deadline - time.time()
    head = f"time budget: until {utc_text(budget.deadline)} ({left:.0f} s from now)"
    if budget.joined:
        return (f"{head}: joined the study's budget of {budget.timeout_s:g} s set by an earlier "
                f"command (this command's {timeout_s:g} s are not used)")
    return f"{head}: a new budget of {timeout_s:g} s"


def baseline_params(config, space) -> dict[str, Any]:
    """The config's own values of the searched parameters (the untuned recipe), when every one
    lies in its distribution; else {}."""
    flat = config.flat()
    values = {key: flat[key] for key in space.parameters}

    def inside(value, distribution) -> bool:
        if isinstance(distribution, optuna.distributions.CategoricalDistribution):
            return value in distribution.choices
        return isinstance(value, (int, float)) and distribution.low <= value <= distribution.high

    return values if all(inside(values[k], d) for k, d in space.parameters.items()) else {}


def fidelity(config, space) -> str:
    """What a trial trains on: ``preset quick (300 / 60 / 150 samples), 75 epochs, median pruner
    after 10 epochs``."""
    from mcgru.data import cases

    counts = cases.resolve(config.case, config.data.preset).sample_counts()
    pruner = space.pruner["name"] + (f" pruner after {space.pruner['n_warmup_steps']} epochs"
                                     if "n_warmup_steps" in space.pruner else " pruner")
    return (f"preset {config.data.preset} ({' / '.join(str(counts[s]) for s in ('train', 'val', 'test'))} "
            f"samples), {config.trainer.max_epochs} epochs, {pruner}")


def _budget_text(job: Job, budget: TimeBudget | None) -> str:
    parts = [f"--trials {job.n_trials}" if job.n_trials is not None else None,
             f"--timeout {budget.timeout_s:g} s (until {utc_text(budget.deadline)})" if budget else None]
    return ", ".join(p for p in parts if p)


def _stopped_by(job: Job, held: int) -> str:
    """Which budget of `job` the study has spent ("trials" first, "time"), else "crash"."""
    if job.n_trials is not None and held >= job.n_trials:
        return "trials"
    if job.deadline is not None and time_budget_spent(job.deadline, job.min_trial_s):
        return "time"
    return "crash"


@dataclass(frozen=True)
class StudyResult:
    """What one `tune` call leaves behind."""

    study_name: str
    storage: str  # password masked
    parent_run_id: str
    n_trials: int  # trials in the study after this call, all states
    added_trials: int  # trials created while this call ran (by any process), all states
    states: dict[str, int]  # state name -> number of trials
    deadline: str | None  # the time budget's end (ISO 8601 UTC); None: no time budget
    stopped_by: str  # "trials" or "time" (that budget is spent), "crash" (workers died before)
    best_value: float | None
    best_params: dict[str, Any] | None
    tuned_path: Path | None
    plots: list[str]
    crashed_workers: list[str]  # names of worker processes that died (not trials that failed)


def _check_arguments(n_trials, timeout_s, workers, heartbeat_s, min_trial_s, storage_wait_s) -> None:
    """`ValueError` for a missing budget or a bad count or duration among `tune`'s arguments."""
    if n_trials is None and timeout_s is None:
        raise ValueError("give n_trials, timeout_s or both: the study needs a budget")
    if n_trials is not None and int(n_trials) < 1:
        raise ValueError(f"n_trials must be >= 1, got {n_trials}")
    if not min_trial_s > 0:
        raise ValueError(f"min_trial_s (--min-trial-time) must be > 0 s, got {min_trial_s}")
    if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s >= min_trial_s):
        raise ValueError(f"timeout_s (--timeout) must be a number of seconds >= min_trial_s "
                         f"(--min-trial-time, {min_trial_s:g} s: no trial could start), got {timeout_s}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if int(heartbeat_s) < 1:
        raise ValueError(f"heartbeat_s must be >= 1, got {heartbeat_s}")
    if not (math.isfinite(storage_wait_s) and storage_wait_s >= 0):
        raise ValueError(f"storage_wait_s (--storage-wait) must be a number of seconds >= 0, got {storage_wait_s}")


def _space_and_config(case: str, model: str, preset: str, overrides: tuple[str, ...], search_space):
    """The search space and the trials' base config (one device, `overrides` applied); `ValueError` for
    a config on several devices, bad pruner options or searched parameters that are no config keys."""
    space = load_search_space(model, search_space)
    config = training.load_config(case, model, preset, ["trainer.devices=1", *overrides])  # not one per core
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
    return space, config


def _checked_study_name(study_name: str) -> str:
    """`study_name`; `ValueError` when it is empty or holds a quote or a backslash."""
    if not study_name or set(study_name) & set("'\"\\"):
        raise ValueError(f"study name {study_name!r} must be non-empty, without quotes or '\\'")
    return study_name


def _open_study(backend, study_name: str, space, config, identity: dict[str, str]) -> tuple[optuna.Study, int]:
    """The study `study_name` of `backend` and the number of trials it held before; a new one records
    `identity` and starts from the config's baseline; `ValueError` for one made for another identity."""
    study = optuna.create_study(
        study_name=study_name, storage=backend, direction=space.direction, load_if_exists=True,
    )
    n_before = len(study.trials)  # trials of earlier calls (the baseline below is this call's)
    if not study.user_attrs:
        for key, value in identity.items():
            study.set_user_attr(key, value)
        default = baseline_params(config, space)
        if default and not study.trials:  # a new study starts from the config it would beat
            study.enqueue_trial(default, user_attrs={"baseline": True})
    recorded = {key: study.user_attrs.get(key) for key in identity}
    if recorded != identity or study.direction.name.lower() != space.direction:
        raise ValueError(
            f"study {study_name!r} was made for {recorded} ({study.direction.name.lower()}), "
            f"not {identity} ({space.direction}): choose another --study name"
        )
    return study, n_before


def _share_budget(backend, study_name: str, timeout_s: float | None, min_trial_s: float) -> TimeBudget | None:
    """The study's time budget, this call's or the one it joins (`share_deadline`), printed; None
    without `timeout_s`."""
    if timeout_s is None:
        return None
    budget = share_deadline(backend, backend.get_study_id_from_name(study_name), float(timeout_s),
                            min_trial_s)
    print(_describe(budget, float(timeout_s)), flush=True)
    return budget


def _start_parent_run(study: optuna.Study, backend, config, space, storage: str) -> tuple[str, Any, str]:
    """The study's MLflow parent run with the search space and the trials' fidelity logged: its id,
    the tracking client and the fidelity line."""
    parent_run_id = parent_run(study, backend, config, study_tags(study, storage))
    client = tracking.Store.from_config(config).client()
    client.log_text(parent_run_id, space.source, "search_space.yaml")
    trained_on = fidelity(config, space)
    client.set_tag(parent_run_id, "optuna.fidelity", trained_on)
    return parent_run_id, client, trained_on


def _reload(job: Job) -> optuna.Study:
    """`job`'s study as the storage holds it now, the trials of killed processes marked FAIL."""
    study = optuna.load_study(study_name=job.study_name, storage=_open(job))
    _fail_stale_trials(study)
    return study


def _run_trials(job: Job, seed: int, workers: int, client) -> list[str]:
    """Run `workers` workers, no more than the trials left to `job.n_trials`, each with its share
    of torch's threads; returns crashed workers' names. Ctrl-C marks the parent run KILLED."""
    study = _reload(job)  # those of a killed process: FAIL now, not when a trial starts
    if job.n_trials is not None:
        workers = min(int(workers), max(0, job.n_trials - len(study.trials)))
    if not workers:
        return []
    job = dataclasses.replace(job, threads=max(1, torch.get_num_threads() // workers))
    seeds = worker_seeds(seed, len(study.trials), workers, process_key())
    try:
        return _run_workers(job, seeds, multiprocessing.get_context("spawn"))
    except KeyboardInterrupt:
        client.set_terminated(job.parent_run_id, status="KILLED")
        raise


def _tag_end(study: optuna.Study, job: Job, budget: TimeBudget | None, client, stopped_by: str) -> None:
    """The parent run's tags on the study's trials, budgets and what stopped it."""
    for key, value in {
        "optuna.n_trials": len(study.trials),
        "optuna.max_trials": "none" if job.n_trials is None else job.n_trials,
        "optuna.timeout_s": "none" if budget is None else f"{budget.timeout_s:g}",
        "optuna.deadline": "none" if budget is None else utc_text(budget.deadline),
        "optuna.stopped_by": stopped_by,
    }.items():
        client.set_tag(job.parent_run_id, key, str(value))


def _keep_best(study: optuna.Study, best, job: Job, budget: TimeBudget | None, client, trained_on: str,
               tuned_dir) -> Path:
    """Keep the best trial's checkpoint, write its parameters to the tuned file and log both to the
    parent run; returns the tuned file's path."""
    keep_best_checkpoint(study, client)
    tuned_path = home.tuned_path(job.case, job.model, job.preset, tuned_dir)
    write_tuned_config(study, tuned_path, job.storage, fidelity=trained_on,
                       budget=_budget_text(job, budget))
    client.log_artifact(job.parent_run_id, str(tuned_path), "tuned")
    client.log_metric(job.parent_run_id, "optuna.best_value", best.value)
    client.set_tag(job.parent_run_id, "optuna.best_trial", str(best.number))
    return tuned_path


def _finish(job: Job, budget: TimeBudget | None, client, trained_on: str, tuned_dir, crashed: list[str],
            n_before: int) -> StudyResult:
    """Log the study's plots, history, end tags and best trial to the parent run and end that run
    unless other processes still run trials under it; `tune`'s result."""
    study = _reload(job)
    plots = log_plots(study, client, job.parent_run_id)
    log_history(study, client, job.parent_run_id)
    stopped_by = _stopped_by(job, len(study.trials))
    _tag_end(study, job, budget, client, stopped_by)
    best = best_trial(study)
    tuned_path = None if best is None else _keep_best(study, best, job, budget, client, trained_on, tuned_dir)
    unfinished = study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING))
    if crashed or not unfinished:  # else other processes still run trials under this parent
        client.set_terminated(job.parent_run_id, status="FAILED" if crashed else "FINISHED")
    return StudyResult(
        study_name=job.study_name, storage=masking.masked(job.storage), parent_run_id=job.parent_run_id,
        n_trials=len(study.trials), added_trials=len(study.trials) - n_before,
        states=state_counts(study.trials),
        deadline=None if budget is None else utc_text(budget.deadline), stopped_by=stopped_by,
        best_value=None if best is None else best.value,
        best_params=None if best is None else dict(best.params),
        tuned_path=tuned_path, plots=plots, crashed_workers=crashed,
    )


def tune(
    case: str,
    model: str,
    *,
    n_trials: int | None = None,
    timeout_s: float | None = None,
    workers: int = 1,
    preset: str = "paper",
    storage: str | None = None,
    study_name: str | None = None,
    overrides: tuple[str, ...] | list[str] = (),
    search_space: str | Path | None = None,
    tuned_dir: str | Path | None = None,
    heartbeat_s: int = HEARTBEAT_S,
    min_trial_s: float = MIN_TRIAL_S,
    storage_wait_s: float = STORAGE_WAIT_S,
) -> StudyResult:
    """Run trials of the study `study_name` (default `<case>-<model>-<preset>`) by `workers`
    processes on this machine until the study holds `n_trials` trials, counted over every
    process on every machine that shares the storage and over all states, or its time budget
    is spent, whichever comes first; then log plots and the best checkpoint and write the best
    parameters to `<tuned_dir>/<case>-<model>-<preset>.yaml` (`mcgru.platform.home.tuned_path`; default
    `<home>/tuned`). A study that holds `n_trials` already runs none. ``storage``: the Optuna
    RDB URL (None: `default_storage`, the home's SQLite file).

    `timeout_s` (s): the study's wall-clock budget, its deadline stored in the study and
    shared by every process that joins while it is ahead (`share_deadline`); none starts a
    trial with less than `min_trial_s` (s) left, and each trial's `trainer.max_time` ends at
    the deadline. At least one of `n_trials` and `timeout_s` is needed (None: no limit).
    `overrides` ("key=value") apply to every trial's config before the trial's parameters.
    `heartbeat_s`: running trials' heartbeat (s); one silent for 3 x that is marked FAIL.
    `storage_wait_s`: how long a PostgreSQL storage may be away (a restart) before a storage
    call fails (s); running trials wait for it and go on (`mcgru.tuning.storage`).
    Raises `ValueError` for bad arguments, before any training.
    """
    _check_arguments(n_trials, timeout_s, workers, heartbeat_s, min_trial_s, storage_wait_s)
    overrides = tuple(overrides)
    storage = default_storage(storage)
    space, config = _space_and_config(case, model, preset, overrides, search_space)
    study_name = _checked_study_name(study_name or default_study_name(case, model, preset))
    backend = open_storage(storage, heartbeat_s=heartbeat_s, wait_s=storage_wait_s)
    identity = {"case": case, "model": model, "preset": preset, "metric": space.metric}
    study, n_before = _open_study(backend, study_name, space, config, identity)
    budget = _share_budget(backend, study_name, timeout_s, min_trial_s)
    training.datamodule(config).prepare_data()  # build the dataset once, before the workers
    parent_run_id, client, trained_on = _start_parent_run(study, backend, config, space, storage)
    job = Job(
        case=case, model=model, preset=preset, overrides=overrides,
        search_space=str(Path(search_space) if search_space else resources.config_path("search_space.yaml")),
        study_name=study_name, storage=storage, config=config.to_dict(), parent_run_id=parent_run_id,
        threads=1, n_trials=None if n_trials is None else int(n_trials),
        deadline=None if budget is None else budget.deadline, min_trial_s=float(min_trial_s),
        heartbeat_s=int(heartbeat_s), storage_wait_s=float(storage_wait_s),
    )
    crashed = _run_trials(job, space.seed, workers, client)
    return _finish(job, budget, client, trained_on, tuned_dir, crashed, n_before)
