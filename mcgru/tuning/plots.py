"""The study's plots (optimisation history, parameter importances, parallel coordinates), and
its history and importances as data."""

from __future__ import annotations

import logging
import tempfile
import warnings
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import optuna
from optuna.trial import TrialState
from optuna.visualization import matplotlib as optuna_plots

_log = logging.getLogger("mcgru.tuning")


def log_plots(study: optuna.Study, client, run_id: str) -> list[str]:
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


def log_history(study: optuna.Study, client, run_id: str) -> None:
    """Every trial as a row of `trials.csv` (number, state, value, parameters, epochs reported,
    start, duration s) and, with 2 completed trials that differ, each parameter's importance
    (Optuna's fANOVA) as metric `optuna.importance.<key>`."""
    frame = study.trials_dataframe(attrs=("number", "state", "value", "params", "datetime_start", "duration"))
    frame["epochs"] = [len(t.intermediate_values) for t in study.trials]
    if "duration" in frame:
        frame["duration"] = frame["duration"].dt.total_seconds()
    with tempfile.TemporaryDirectory() as tmp:
        frame.to_csv(Path(tmp) / "trials.csv", index=False)
        client.log_artifact(run_id, str(Path(tmp) / "trials.csv"))
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if len(complete) < 2 or len({repr(t.params) for t in complete}) < 2:
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            importances = optuna.importance.get_param_importances(study)
        except (RuntimeError, ValueError) as err:  # e.g. every completed trial alike in a parameter
            _log.info("no parameter importances: %s", err)
            return
    for key, value in importances.items():
        client.log_metric(run_id, f"optuna.importance.{key}", float(value))
