"""Optuna studies over `configs/search_space.yaml`: successive halving whose last rung is the
target preset's own schedule, per case and model.

Each trial is one training, by `mcgru.training.train` (the function `mcgru train` calls), of one
configuration at one rung: the trial's parameters applied as config overrides and
`trainer.max_epochs` set to the rung's epochs (the recipe's cosine compressed to them, trained
from scratch: what `mcgru train --max-epochs N` trains). It returns the validation metric
(`val/loss`, the best epoch's value, by default). Rung 0 holds the default (the config's own
values, trial 0) and configurations from TPE; the best of each rung by validation go on to the
next (`mcgru.tuning.ladder`); the default goes on always, so the study states, at the target,
whether its best beats the default (parent-run metrics `optuna.best_target_val_loss`,
`optuna.default_target_val_loss`, and `optuna.rank_transfer.<rung>`, Spearman's rho between a
rung's ranking and the target's).

Studies live in an Optuna RDB storage: an SQLite file, `<home>/mlruns/optuna.db`, by default (`mcgru.platform.home`),
or a PostgreSQL database that processes on several machines share (Optuna's distributed mode).
The ladder counts the whole study, every process on every machine: the storage creates rung 0's
trials only under a lock shared by all of them, after counting the study's trials
(`mcgru.tuning.storage`), and each promotion is made once, under the same lock.
`timeout_s` is the study's wall-clock budget: its deadline is stored in the study, shared by
every process that joins before it passes; no training starts with less than `min_trial_s` left,
and a started one runs its rung's schedule to the end. A trial that raises is recorded FAIL, its
error in the trial's user attribute `error`, and the study goes on; a trial whose process was
killed stops sending heartbeats and is marked FAIL.

MLflow: one parent run per study (tags case, model, study, storage, target preset, rungs) and one
child run per trial (its config params and per-epoch metrics from `train`, tags `optuna.state`
COMPLETE | FAIL, `optuna.rung`, `optuna.epochs` and `optuna.error`, metric `optuna.value`); the
study's plots are artifacts of the parent. Checkpoints: every trial's run logs the portable
checkpoint as `train` does; when a call ends, only the target rung's best keeps it (the other
runs' `checkpoint/` artifacts are deleted), and each trial's local Lightning checkpoint folder is
removed when the trial ends (trials are not resumed; the study is).
"""

import importlib

# name -> submodule; imported on first use (PEP 562), so that `mcgru.tuning.storage` alone, as a
# worker creating trials needs it, does not import torch, Lightning and MLflow
_EXPORTS = {
    "tune": "study", "StudyResult": "study", "worker_seeds": "study", "baseline_params": "study",
    "load_search_space": "space", "SearchSpace": "space",
    "summary_table": "results", "write_tuned_config": "results",
    "PARENT_RUNS_ATTR": "runs",
    "load_study": "storage", "open_storage": "storage", "default_study_name": "storage",
    "default_storage": "storage", "StudyStorage": "storage", "TrialBudgetSpent": "storage",
    "DEADLINE_ATTR": "storage", "MIN_TRIAL_S": "storage", "share_deadline": "storage",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'mcgru.tuning' has no attribute {name!r}")
    return getattr(importlib.import_module(f"mcgru.tuning.{_EXPORTS[name]}"), name)
