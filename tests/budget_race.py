"""A contender for a study's trial budget, in a module of its own so that the spawned processes
of tests/test_cluster_optuna.py import nothing heavier than Optuna."""

from __future__ import annotations

import warnings

import optuna

from mcgru.tuning.storage import TrialBudgetSpent, open_storage


def race_for_trials(url: str, name: str, budget: int, ready, go, made) -> None:
    """Create-and-finish trials of study `name` as fast as possible until the budget is spent;
    put how many this process made on the queue `made`."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # ask/tell without optimize: no heartbeat thread, which Optuna warns about; none is needed here
    warnings.filterwarnings("ignore", message="Heartbeat of storage")
    study = optuna.load_study(study_name=name, storage=open_storage(url, budget=budget))
    ready.wait()
    go.wait()
    count = 0
    try:
        while True:
            trial = study.ask()
            study.tell(trial, 0.0)
            count += 1
    except TrialBudgetSpent:
        made.put(count)
