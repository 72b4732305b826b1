"""The study's plots (optimisation history of every training; parameter importances and parallel
coordinates of rung 0, where every configuration trained at one fidelity), and its history and
importances as data."""

from __future__ import annotations

import logging
import tempfile
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import optuna
import pandas as pd
from optuna.trial import TrialState
from optuna.visualization import matplotlib as optuna_plots

from mcgru.tuning.ladder import config_of, rung_of

_log = logging.getLogger("mcgru.tuning")


def first_rung(study: optuna.Study) -> optuna.Study:
    """An in-memory study of `study`'s completed rung-0 trials (one fidelity, every configuration)."""
    rung0 = optuna.create_study(direction=study.direction)
    rung0.add_trials([t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                      if rung_of(t) == 0])
    return rung0


def log_plots(study: optuna.Study, client, run_id: str) -> list[str]:
    """Optimisation history (every training), parameter importances and parallel coordinates
    (rung 0) as PNG artifacts.

    Returns the artifact paths logged; a plot the study cannot support yet is skipped.
    """
    rung0 = first_rung(study)
    complete = rung0.get_trials(deepcopy=False)
    varying = [
        name for name in {n for t in complete for n in t.params}
        if len({repr(t.params.get(name)) for t in complete}) > 1
    ]
    plots = {}
    if study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        plots["optimization_history"] = (optuna_plots.plot_optimization_history, study)
    if len(complete) >= 2 and varying:
        plots["param_importances"] = (optuna_plots.plot_param_importances, rung0)
        plots["parallel_coordinate"] = (optuna_plots.plot_parallel_coordinate, rung0)
    else:
        _log.info("importance and parallel-coordinate plots need 2 completed rung-0 trials that differ")
    logged = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        for name, (plot, of) in plots.items():
            axes = plot(of)
            figure = np.ravel(axes)[0].figure
            figure.set_size_inches(9, 5.5)
            figure.tight_layout()
            client.log_figure(run_id, figure, f"plots/{name}.png")
            plt.close(figure)
            logged.append(f"plots/{name}.png")
    return logged


def log_history(study: optuna.Study, client, run_id: str) -> None:
    """Every trial as a row of `trials.csv` (number, state, rung, config, value, parameters, start,
    duration s) and, with 2 completed rung-0 trials that differ, each parameter's importance there
    (Optuna's fANOVA) as metric `optuna.importance.<key>`."""
    frame = study.trials_dataframe(attrs=("number", "state", "value", "params", "datetime_start", "duration"))
    frame.insert(2, "rung", [rung_of(t) for t in study.trials])
    frame.insert(3, "config", [config_of(t) for t in study.trials])
    if "duration" in frame:  # None for a trial queued but not run (a deadline stopped the ladder)
        frame["duration"] = pd.to_timedelta(frame["duration"]).dt.total_seconds()
    with tempfile.TemporaryDirectory() as tmp:
        frame.to_csv(Path(tmp) / "trials.csv", index=False)
        client.log_artifact(run_id, str(Path(tmp) / "trials.csv"))
    rung0 = first_rung(study)
    complete = rung0.get_trials(deepcopy=False)
    if len(complete) < 2 or len({repr(t.params) for t in complete}) < 2:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            importances = optuna.importance.get_param_importances(rung0)
        except (RuntimeError, ValueError) as err:  # e.g. every completed trial alike in a parameter
            _log.info("no parameter importances: %s", err)
            return
    for key, value in importances.items():
        client.log_metric(run_id, f"optuna.importance.{key}", float(value))
