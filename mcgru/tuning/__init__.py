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

from mcgru.tuning.results import summary_table, write_tuned_config
from mcgru.tuning.runs import PARENT_RUNS_ATTR
from mcgru.tuning.space import SearchSpace, load_search_space
from mcgru.tuning.storage import DEFAULT_STORAGE, default_study_name, load_study, open_storage
from mcgru.tuning.study import StudyResult, tune, worker_seeds

__all__ = ["tune", "StudyResult", "worker_seeds", "load_search_space", "SearchSpace", "summary_table",
           "write_tuned_config", "load_study", "open_storage", "default_study_name", "DEFAULT_STORAGE",
           "PARENT_RUNS_ATTR"]
