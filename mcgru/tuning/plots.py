"""The study's plots (optimisation history, parameter importances, parallel coordinates)."""

from __future__ import annotations

import logging
import warnings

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
