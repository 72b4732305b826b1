"""Optuna studies over `tuning/search_space.yaml`: pick the network size per case and model.

The objective is `mcgru.training.train`, the function `mcgru train` calls, with the trial's
parameters applied as config overrides; it returns the validation metric (`val/loss`, the best
epoch's value, by default). TPE samples; a median or Hyperband pruner stops poor trials, fed once
per epoch by optuna-integration's Lightning pruning callback.

Studies live in an Optuna RDB storage: an SQLite file, `<home>/mlruns/optuna.db`, by default (`mcgru.platform.home`),
or a PostgreSQL database that processes on several machines share (Optuna's distributed mode).
`n_trials` is the study's total, over every process on every machine and all states: the
storage creates a trial only under a lock shared by all of them, after counting the study's
trials (`mcgru.tuning.storage`); raising `n_trials` adds trials to an existing study.
`timeout_s` is the study's wall-clock budget: its deadline is stored in the study, shared by
every process that joins before it passes, checked by the storage under the same lock (no
trial starts with less than `min_trial_s` left) and each trial's `trainer.max_time`. A trial
that raises is recorded FAIL, its error in the trial's user attribute `error`, and the study
goes on; a trial whose process was killed stops sending heartbeats and is marked FAIL.

MLflow: one parent run per study (tags case, model, study, storage) and one child run per trial
(its config params and per-epoch metrics from `train`, tags `optuna.state` COMPLETE | PRUNED |
FAIL and `optuna.error`, metric `optuna.value`); the study's plots are artifacts of the parent.
Checkpoints: every trial's run logs the portable checkpoint as `train` does; when a call ends,
only the study's best trial keeps it (the other runs' `checkpoint/` artifacts are deleted), and
each trial's local Lightning checkpoint folder is removed when the trial ends (trials are not
resumed; the study is).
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
