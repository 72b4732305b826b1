"""`tune`: a successive-halving study whose last rung is the target preset's own schedule, its
trainings run by worker processes on this machine, up to the ladder's end or the study's time
budget."""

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

from mcgru import tracking, training
from mcgru.platform import home, masking, resources
from mcgru.platform.cores import usable_cores
from mcgru.tuning.ladder import (
    DEFAULT_CONFIG,
    UNFINISHED,
    best_trial,
    finished,
    promote,
    rank_transfer,
    target_trials,
)
from mcgru.tuning.objective import Job, Objective, worker_name
from mcgru.tuning.plots import log_history, log_plots
from mcgru.tuning.results import state_counts, write_tuned_config
from mcgru.tuning.runs import keep_best_checkpoint, mark_stale_trial, parent_run, study_tags
from mcgru.tuning.space import Rung, check_ladder, ladder_text, load_search_space, parse_rungs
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
POLL_S = 5.0
"""How often a worker with nothing to run looks again for a rung to promote or a trial to take (s)."""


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
    """Run trainings of `job`'s ladder: the queued ones (the default's, the promoted), new rung-0
    configurations while rung 0 has fewer than its count (the storage refuses more,
    `TrialBudgetSpent`), and each rung's promotion once the rung below has ended (under the
    study's "trials" lock, so one process of one machine makes it); until no training is left or
    runs, or less than `job.min_trial_s` is left before `job.deadline` (a started training runs
    its rung's schedule to its end)."""
    torch.set_num_threads(job.threads)
    space = load_search_space(job.model, job.search_space, job.case)
    backend = _open(job, budgets=True)
    study = optuna.load_study(
        study_name=job.study_name, storage=backend,
        sampler=optuna.samplers.TPESampler(seed=seed, n_startup_trials=space.n_startup_trials),
    )
    objective = Objective(job, space)

    def spent(*_) -> bool:
        return job.deadline is not None and time_budget_spent(job.deadline, job.min_trial_s)

    while not spent():
        try:  # stops at the deadline too: a queued trial is taken without the storage's check
            study.optimize(objective, catch=(Exception,), gc_after_trial=True,
                           callbacks=[lambda s, t: s.stop() if spent() else None])
        except TrialBudgetSpent as done:
            _log.info("worker %s: %s", worker_name(), done)
        with backend.lock(study._study_id, "trials"):
            if promote(study, job.rung_configs):
                continue
        if not study.get_trials(deepcopy=False, states=UNFINISHED):
            return  # the ladder is done: nothing to promote, nothing that runs
        time.sleep(POLL_S)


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


def fidelity(config, rungs: tuple[Rung, ...]) -> str:
    """What the trials train on: ``preset paper (3000 / 240 / 150 samples), rungs 8x5 4x15 3x120
    (epochs; the last the target's schedule)``."""
    from mcgru.data import cases

    counts = cases.resolve(config.case, config.data.preset).sample_counts()
    return (f"preset {config.data.preset} ({' / '.join(str(counts[s]) for s in ('train', 'val', 'test'))} "
            f"samples), rungs {ladder_text(rungs)} (configurations x epochs; the last the target's schedule)")


def plan(config, rungs: tuple[Rung, ...], epoch_s: float | None, workers: int, devices: int) -> str:
    """What the study runs and costs, printed at its start: each rung's configurations and epochs,
    the epochs in all and, at the paper preset with the case's measured `epoch_s` (s per epoch
    on 2 cores), the time that makes on `workers` x `devices` processes (an estimate)."""
    lines = [f"plan: successive halving of {config.model.name} on {config.case}, preset {config.data.preset}, "
             f"{workers} worker(s) x {devices} device(s); each rung trains from scratch, its "
             f"{config.optim.scheduler} schedule over the rung's epochs; the default (trial 0) in every rung"]
    for index, rung in enumerate(rungs):
        lines.append(f"  rung {index}: {rung.configs:3d} configuration(s) x {rung.epochs:4d} epochs"
                     + (" (the target's schedule)" if index == len(rungs) - 1 else ""))
    epochs = sum(rung.configs * rung.epochs for rung in rungs)
    early = " at most" if config.optim.scheduler != "cosine" else ""  # early stopping ends sooner
    cost = f"  {epochs} epochs in all{early}"
    if epoch_s is not None and config.data.preset == "paper":
        minutes = epochs * epoch_s * 2 / min(workers * devices, max(2, usable_cores())) / 60
        cost += (f", about {minutes:.0f} min{early} at {epoch_s:g} s per epoch on 2 cores (the search space's "
                 "epoch_s, measured on the default recipe) plus each training's start and test: an estimate")
    return "\n".join([*lines, cost])


def _budget_text(job: Job, budget: TimeBudget | None) -> str:
    parts = [f"rungs {ladder_text(Rung(c, e) for c, e in zip(job.rung_configs, job.rung_epochs))}",
             f"--timeout {budget.timeout_s:g} s (until {utc_text(budget.deadline)})" if budget else None]
    return ", ".join(p for p in parts if p)


def _stopped_by(job: Job, study: optuna.Study) -> str:
    """Why the study stopped: "ladder" (its target rung has ended), "time" (the time budget is
    spent), else "crash"."""
    if finished(study, job.rung_configs):
        return "ladder"
    if job.deadline is not None and time_budget_spent(job.deadline, job.min_trial_s):
        return "time"
    return "crash"


@dataclass(frozen=True)
class StudyResult:
    """What one `tune` call leaves behind."""

    study_name: str
    storage: str  # password masked
    parent_run_id: str
    n_trials: int  # trials (trainings) in the study after this call, all states
    added_trials: int  # trials created while this call ran (by any process), all states
    states: dict[str, int]  # state name -> number of trials
    deadline: str | None  # the time budget's end (ISO 8601 UTC); None: no time budget
    stopped_by: str  # "ladder" (its target rung ended), "time" (the budget is spent), "crash" (workers died)
    best_value: float | None  # the best value at the target rung (validation)
    best_params: dict[str, Any] | None
    default_value: float | None  # the default's value at the target rung
    default_wins: bool | None  # whether the default is the best at the target (None: nothing there)
    rank_transfer: dict[int, float]  # rung -> Spearman's rho of its ranking with the target's
    tuned_path: Path | None
    plots: list[str]
    crashed_workers: list[str]  # names of worker processes that died (not trials that failed)


def _check_arguments(timeout_s, workers, devices, heartbeat_s, min_trial_s, storage_wait_s) -> None:
    """`ValueError` for a bad count or duration among `tune`'s arguments."""
    if not min_trial_s > 0:
        raise ValueError(f"min_trial_s (--min-trial-time) must be > 0 s, got {min_trial_s}")
    if timeout_s is not None and not (math.isfinite(timeout_s) and timeout_s >= min_trial_s):
        raise ValueError(f"timeout_s (--timeout) must be a number of seconds >= min_trial_s "
                         f"(--min-trial-time, {min_trial_s:g} s: no trial could start), got {timeout_s}")
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if devices is not None and int(devices) < 1:
        raise ValueError(f"devices must be >= 1, got {devices}")
    if int(heartbeat_s) < 1:
        raise ValueError(f"heartbeat_s must be >= 1, got {heartbeat_s}")
    if not (math.isfinite(storage_wait_s) and storage_wait_s >= 0):
        raise ValueError(f"storage_wait_s (--storage-wait) must be a number of seconds >= 0, got {storage_wait_s}")


def _space_and_config(case: str, model: str, preset: str, overrides: tuple[str, ...], search_space,
                      rungs, devices: int):
    """The search space, the trials' base config (`devices` processes each, `overrides` applied)
    and the rung ladder (`rungs`, CLI texts such as "8x5", else the search space's), its target
    rung's epochs filled in; `ValueError` for a strategy other than ddp_spawn on several devices,
    a bad ladder, a default outside the space or searched parameters that are no config keys."""
    space = load_search_space(model, search_space, case)
    layout = [f"trainer.devices={devices}"] + (["trainer.strategy=ddp_spawn"] if devices > 1 else [])
    config = training.load_config(case, model, preset, [*layout, *overrides])
    if config.trainer.devices != devices or config.trainer.strategy != ("ddp_spawn" if devices > 1 else "auto"):
        raise ValueError(
            "a trial trains on --devices processes (trainer.devices; several: strategy ddp_spawn, as a "
            f"worker cannot start the command again); got devices={config.trainer.devices!r}, "
            f"strategy={config.trainer.strategy!r}: give --devices, not --set trainer.devices / strategy")
    ladder = parse_rungs(rungs) if rungs else space.rungs
    check_ladder(ladder, config.trainer.max_epochs, config.trainer.check_val_every_n_epoch)
    ladder = (*ladder[:-1], Rung(ladder[-1].configs, config.trainer.max_epochs))
    missing = [key for key in space.parameters if key not in config.flat()]
    if missing:
        raise ValueError(f"search space parameter(s) {missing} are not training-config keys")
    if not baseline_params(config, space):
        flat = config.flat()
        raise ValueError(f"the config's own values {({k: flat[k] for k in space.parameters})} do not all lie in "
                         "the search space: the default (trial 0) must be one of its configurations")
    return space, config, ladder


def _checked_study_name(study_name: str) -> str:
    """`study_name`; `ValueError` when it is empty or holds a quote or a backslash."""
    if not study_name or set(study_name) & set("'\"\\"):
        raise ValueError(f"study name {study_name!r} must be non-empty, without quotes or '\\'")
    return study_name


def _open_study(backend, study_name: str, space, config, identity: dict[str, str],
                n_rungs: int) -> tuple[optuna.Study, int]:
    """The study `study_name` of `backend` and the number of trials it held before; a new one records
    `identity` and queues the default (the config's own values) at every one of the `n_rungs` rungs
    (trials 0 to n_rungs - 1); `ValueError` for one made for another identity or ladder."""
    study = optuna.create_study(
        study_name=study_name, storage=backend, direction=space.direction, load_if_exists=True,
    )
    n_before = len(study.trials)  # trials of earlier calls (the default's below are this call's)
    if not study.user_attrs:
        if study.trials:
            raise ValueError(f"study {study_name!r} holds trials that `mcgru tune` did not make: "
                             "choose another --study name")
        for key, value in identity.items():
            study.set_user_attr(key, value)
        for rung in range(n_rungs):  # queued first: the default reaches the target, whatever the rest
            study.enqueue_trial(baseline_params(config, space),
                                user_attrs={"rung": rung, "config": DEFAULT_CONFIG, "baseline": True},
                                skip_if_exists=False)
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


def _start_parent_run(study: optuna.Study, backend, config, space, storage: str,
                      rungs: tuple[Rung, ...]) -> tuple[str, Any, str]:
    """The study's MLflow parent run with the search space, the trials' fidelity and the target
    preset logged: its id, the tracking client and the fidelity line."""
    parent_run_id = parent_run(study, backend, config, study_tags(study, storage))
    client = tracking.Store.from_config(config).client()
    client.log_text(parent_run_id, space.source, "search_space.yaml")
    trained_on = fidelity(config, rungs)
    client.set_tag(parent_run_id, "optuna.fidelity", trained_on)
    client.set_tag(parent_run_id, "optuna.target_preset", config.data.preset)
    client.set_tag(parent_run_id, "optuna.rungs", ladder_text(rungs))
    return parent_run_id, client, trained_on


def _reload(job: Job) -> optuna.Study:
    """`job`'s study as the storage holds it now, the trials of killed processes marked FAIL."""
    study = optuna.load_study(study_name=job.study_name, storage=_open(job))
    _fail_stale_trials(study)
    return study


def _run_trials(job: Job, seed: int, workers: int, client) -> list[str]:
    """Run `workers` workers (none when the ladder has ended), each with its share of torch's
    threads; returns crashed workers' names. Ctrl-C marks the parent run KILLED."""
    study = _reload(job)  # those of a killed process: FAIL now, not when a trial starts
    if finished(study, job.rung_configs):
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
        "optuna.timeout_s": "none" if budget is None else f"{budget.timeout_s:g}",
        "optuna.deadline": "none" if budget is None else utc_text(budget.deadline),
        "optuna.stopped_by": stopped_by,
    }.items():
        client.set_tag(job.parent_run_id, key, str(value))


def _log_target(study: optuna.Study, job: Job, client, metric: str) -> tuple[Any, Any, dict[int, float]]:
    """Log the target rung's verdict to the parent run: metrics `optuna.best_target_<metric>`,
    `optuna.default_target_<metric>` (``val/loss`` -> ``val_loss``), `optuna.rank_transfer.<rung>`,
    tags `optuna.best_trial`, `optuna.best_config`, `optuna.default_wins`; returns the best and
    the default's target trials (None: none completed there) and the rank transfer."""
    n_rungs = len(job.rung_configs)
    best, default = best_trial(study, n_rungs), target_trials(study, n_rungs).get(DEFAULT_CONFIG)
    key = metric.replace("/", "_")
    transfer = rank_transfer(study, n_rungs)
    for rung, rho in transfer.items():
        client.log_metric(job.parent_run_id, f"optuna.rank_transfer.{rung}", rho)
    if default is not None:
        client.log_metric(job.parent_run_id, f"optuna.default_target_{key}", default.value)
    if best is not None:
        client.log_metric(job.parent_run_id, f"optuna.best_target_{key}", best.value)
        client.set_tag(job.parent_run_id, "optuna.best_trial", str(best.number))
        client.set_tag(job.parent_run_id, "optuna.best_config", str(best.user_attrs["config"]))
        client.set_tag(job.parent_run_id, "optuna.default_wins",
                       str(best.user_attrs["config"] == DEFAULT_CONFIG).lower())
    return best, default, transfer


def _keep_best(study: optuna.Study, best, default, job: Job, budget: TimeBudget | None, client,
               trained_on: str, tuned_dir) -> Path:
    """Keep the best target trial's checkpoint, write its parameters to the tuned file (with the
    verdict against `default`) and log it to the parent run; returns the tuned file's path."""
    keep_best_checkpoint(study, best, client)
    tuned_path = home.tuned_path(job.case, job.model, job.preset, tuned_dir)
    write_tuned_config(study, best, default, tuned_path, job.storage, fidelity=trained_on,
                       budget=_budget_text(job, budget))
    client.log_artifact(job.parent_run_id, str(tuned_path), "tuned")
    return tuned_path


def _finish(job: Job, budget: TimeBudget | None, client, trained_on: str, tuned_dir, crashed: list[str],
            n_before: int, metric: str) -> StudyResult:
    """Log the study's plots, history, end tags and target verdict to the parent run and end that
    run unless other processes still run trials under it; `tune`'s result."""
    study = _reload(job)
    plots = log_plots(study, client, job.parent_run_id)
    log_history(study, client, job.parent_run_id)
    stopped_by = _stopped_by(job, study)
    _tag_end(study, job, budget, client, stopped_by)
    best, default, transfer = _log_target(study, job, client, metric)
    tuned_path = None if best is None else _keep_best(study, best, default, job, budget, client, trained_on,
                                                      tuned_dir)
    unfinished = study.get_trials(deepcopy=False, states=UNFINISHED)
    if crashed or not unfinished:  # else other processes still run trials under this parent
        client.set_terminated(job.parent_run_id, status="FAILED" if crashed else "FINISHED")
    return StudyResult(
        study_name=job.study_name, storage=masking.masked(job.storage), parent_run_id=job.parent_run_id,
        n_trials=len(study.trials), added_trials=len(study.trials) - n_before,
        states=state_counts(study.trials),
        deadline=None if budget is None else utc_text(budget.deadline), stopped_by=stopped_by,
        best_value=None if best is None else best.value,
        best_params=None if best is None else dict(best.params),
        default_value=None if default is None else default.value,
        default_wins=None if best is None else best.user_attrs["config"] == DEFAULT_CONFIG,
        rank_transfer=transfer, tuned_path=tuned_path, plots=plots, crashed_workers=crashed,
    )


def tune(
    case: str,
    model: str,
    *,
    rungs: list[str] | tuple[str, ...] | None = None,
    timeout_s: float | None = None,
    workers: int = 1,
    devices: int | None = None,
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
    """Run the successive-halving study `study_name` (default `<case>-<model>-<preset>`) of
    `case` x `model` on `preset` (the target) by `workers` processes on this machine, each
    training on `devices` processes (None: this machine's cores shared out over the workers),
    until its ladder has ended or its time budget is spent; then log its verdict and the best
    checkpoint and write the target rung's best parameters to
    `<tuned_dir>/<case>-<model>-<preset>.yaml` (`mcgru.platform.home.tuned_path`; default
    `<home>/tuned`). ``storage``: the Optuna RDB URL (None: `default_storage`, the home's
    SQLite file). Prints the plan (`plan`) before any training.

    `rungs`: the ladder as ``["8x5", "4x15", "3"]`` (configurations x epochs; the last, the
    target, configurations only; None: the search space's for `case`). A new study queues the
    default at every rung; the storage creates the other configurations of rung 0 from the
    sampler, up to the rung's count (over every process on every machine); each higher rung is
    enqueued once the rung below has ended (`mcgru.tuning.ladder`). A stopped study is resumed
    by the same call. `timeout_s` (s): the study's wall-clock budget, its deadline stored in the
    study and shared by every process that joins while it is ahead (`share_deadline`); no
    training starts with less than `min_trial_s` (s) left, and one that started runs its rung's
    schedule to the end (a rung cut short would not be that rung). None: the ladder alone bounds it.
    `overrides` ("key=value") apply to every trial's config before the trial's parameters.
    `heartbeat_s`: running trials' heartbeat (s); one silent for 3 x that is marked FAIL.
    `storage_wait_s`: how long a PostgreSQL storage may be away (a restart) before a storage
    call fails (s); running trials wait for it and go on (`mcgru.tuning.storage`).
    Raises `ValueError` for bad arguments (a bad ladder among them), before any training.
    """
    _check_arguments(timeout_s, workers, devices, heartbeat_s, min_trial_s, storage_wait_s)
    overrides = tuple(overrides)
    devices = int(devices) if devices is not None else max(1, usable_cores() // int(workers))
    storage = default_storage(storage)
    space, config, ladder = _space_and_config(case, model, preset, overrides, search_space, rungs, devices)
    study_name = _checked_study_name(study_name or default_study_name(case, model, preset))
    print(plan(config, ladder, space.epoch_s, int(workers), devices), flush=True)
    backend = open_storage(storage, heartbeat_s=heartbeat_s, wait_s=storage_wait_s)
    identity = {"case": case, "model": model, "preset": preset, "metric": space.metric,
                "rungs": ladder_text(ladder)}
    study, n_before = _open_study(backend, study_name, space, config, identity, len(ladder))
    budget = _share_budget(backend, study_name, timeout_s, min_trial_s)
    training.datamodule(config).prepare_data()  # build the dataset once, before the workers
    parent_run_id, client, trained_on = _start_parent_run(study, backend, config, space, storage, ladder)
    job = Job(
        case=case, model=model, preset=preset, overrides=overrides,
        search_space=str(Path(search_space) if search_space else resources.config_path("search_space.yaml")),
        study_name=study_name, storage=storage, config=config.to_dict(), parent_run_id=parent_run_id,
        threads=1, rung_epochs=tuple(r.epochs for r in ladder), rung_configs=tuple(r.configs for r in ladder),
        n_trials=len(ladder) + ladder[0].configs - 1,  # the default's queued trials + rung 0's others
        deadline=None if budget is None else budget.deadline, min_trial_s=float(min_trial_s),
        heartbeat_s=int(heartbeat_s), storage_wait_s=float(storage_wait_s),
    )
    crashed = _run_trials(job, space.seed, workers, client)
    return _finish(job, budget, client, trained_on, tuned_dir, crashed, n_before, space.metric)
