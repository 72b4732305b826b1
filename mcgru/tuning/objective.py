"""One trial: the config of its parameters, trained by `mcgru.training.train`, its run tagged."""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna
import yaml
from optuna_integration import PyTorchLightningPruningCallback

from mcgru import training
from mcgru.config import apply_overrides
from mcgru.tuning.runs import tag_child_run, trial_run_name
from mcgru.tuning.space import SearchSpace, suggest


@dataclass(frozen=True)
class Job:
    """What a worker process needs (plain, picklable values)."""

    case: str
    model: str
    preset: str
    overrides: tuple[str, ...]
    search_space: str
    study_name: str
    storage: str
    config: dict[str, Any]  # the trials' base config (`Config.to_dict` of load_config with `overrides`)
    parent_run_id: str
    threads: int  # torch threads per worker
    n_trials: int | None  # the study's total (every process, every machine, all states); None: no limit
    deadline: float | None  # the study's time budget's end (Unix time, s); None: no limit
    min_trial_s: float  # no trial starts with less than this left before `deadline` (s)
    heartbeat_s: int  # heartbeat interval of running trials (s)
    storage_wait_s: float  # how long a storage call waits for a PostgreSQL server that went away (s)


def worker_name() -> str:
    """`host:pid`, the trial user attribute `worker` (who ran a trial, who stopped beating)."""
    return f"{socket.gethostname()}:{os.getpid()}"


def config_value(value: Any) -> str:
    """`value` as the text of a `key=value` override (YAML, so floats stay floats)."""
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def trial_max_time(max_time: str | None, seconds_left: float) -> str:
    """`trainer.max_time` (DD:HH:MM:SS) of a trial with `seconds_left` (s) before the deadline:
    the smaller of that and the config's `max_time` (None: no limit of its own)."""
    left = max(0, int(seconds_left))
    if max_time is not None:
        days, hours, minutes, seconds = (int(part) for part in max_time.split(":"))
        left = min(left, ((days * 24 + hours) * 60 + minutes) * 60 + seconds)
    days, left = divmod(left, 86400)
    hours, left = divmod(left, 3600)
    return f"{days:02d}:{hours:02d}:{left // 60:02d}:{left % 60:02d}"


class Objective:
    """Train one trial's config and return the study's metric; tag its MLflow child run."""

    def __init__(self, job: Job, space: SearchSpace):
        self.job = job
        self.space = space

    def __call__(self, trial: optuna.Trial) -> float:
        job, space = self.job, self.space
        run_name = trial_run_name(job.study_name, trial.number)
        trial.set_user_attr("worker", worker_name())
        params = {key: suggest(trial, key, dist) for key, dist in space.parameters.items()}
        state, error, value = "FAIL", None, None
        try:
            settings = [f"{k}={config_value(v)}" for k, v in params.items()]
            if job.deadline is not None:  # the fit stops at the deadline; its best epoch is tested
                max_time = trial_max_time(job.config["trainer"]["max_time"], job.deadline - time.time())
                settings.append(f"trainer.max_time={config_value(max_time)}")
            config = apply_overrides(job.config, settings)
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
            run_id = tag_child_run(job, trial.number, params, state, error, value)
            trial.set_user_attr("mlflow_run_id", run_id)
