"""The paper's comparison protocol (Tables 6 and 12, CI figures): generalising models against
GRU/LSTM trained on one fixed structure, all scored on that structure's test records.

GRU and LSTM see only the fixed structure (Bouc-Wen: k = 90 kN/m, m = 220 kg; column: test
column 2); MC-GRU and the `_static` models are trained on the training structures, for which the
fixed structure is unseen. One parent MLflow run holds the table and the CI distributions; each
model's training is a child run.
"""

from __future__ import annotations

import datetime
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

from mcgru import checkpoints, reports, tracking
from mcgru.config import load_config, print_config
from mcgru.data.cases import fixed_structure_names
from mcgru.evaluation import evaluate
from mcgru.training import datamodule, train

FIXED_STRUCTURE_MODELS = ("gru", "lstm")
GENERALISING_MODELS = ("mcgru", "gru_static", "lstm_static")
PREFIX = "compare"


def compare(case: str, preset: str = "paper", *, overrides=(),
            models=FIXED_STRUCTURE_MODELS + GENERALISING_MODELS,
            fixed_structure: str | None = None, config_files=(), print_only: bool = False) -> pd.DataFrame | None:
    """Train every model of `models` and score it on the fixed structure's test records.

    Args:
        config_files: the user's own YAML layers of every model's config.
        print_only: print each model's merged config and return None, training nothing.

    Returns:
        One row per model: model, trained_on, mse (m²), mae (m), r2, ci_mean, ci_median,
        n_samples, run_id (the child run).

    Raises:
        ValueError: the case has no fixed structure, or a bad model / preset / override; all
            configs are validated before anything trains.
    """
    names = fixed_structure_names(case)
    if not names:
        raise ValueError(f"case {case!r} has no fixed structure to compare on")
    fixed = fixed_structure or names[0]
    if fixed not in names:
        raise ValueError(f"unknown fixed structure {fixed!r}; valid: {', '.join(names)}")
    configs = {model: load_config(case, model, preset, [
        *overrides, *([f"data.fixed_structure={fixed}"] if model in FIXED_STRUCTURE_MODELS else [])],
        config_files=config_files) for model in models}
    if print_only:
        for model, config in configs.items():
            print(f"# {model}\n{print_config(config)}")
        return None
    store = tracking.Store.from_config(next(iter(configs.values())))
    client = store.client()
    time = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    parent = client.create_run(
        store.experiment_id(next(iter(configs.values())).tracking.experiment),
        tags={MLFLOW_RUN_NAME: f"{case}-compare-{time}", "case": case, "preset": preset,
              "model": "compare", "fixed_structure": fixed, "git_commit": tracking.git_commit()},
    ).info.run_id
    rows, ci = [], {}
    try:
        for model, config in configs.items():
            result = train(config, parent_run_id=parent)
            module = checkpoints.load(tracking.download(store, result["run_id"], tracking.CHECKPOINT_ARTIFACT))
            dm = datamodule(config, scalers=module.scalers, fixed_structure=fixed)
            evaluation = evaluate(module, dm, prefix=PREFIX, accelerator=config.trainer.accelerator)
            tracking.log_metrics(client, result["run_id"], evaluation.metrics)
            tracking.log_metrics(client, parent, {f"{model}/{k.split('/', 1)[1]}": v
                                                  for k, v in evaluation.metrics.items()})
            scores = {k.split("/", 1)[1]: v for k, v in evaluation.metrics.items()}
            rows.append({"model": model, "trained_on": fixed if model in FIXED_STRUCTURE_MODELS
                         else "training structures", **scores, "run_id": result["run_id"]})
            ci[model] = evaluation.ci
    except BaseException:
        client.set_terminated(parent, "FAILED")
        raise
    table = pd.DataFrame(rows)
    client.log_table(parent, data=table, artifact_file="compare/table.json")
    with tempfile.TemporaryDirectory() as tmp:
        table.to_csv(Path(tmp) / "table.csv", index=False)
        reports.plot_ci_histogram(ci, Path(tmp) / "ci_histogram.png")
        np.savez(Path(tmp) / "ci.npz", **ci)
        client.log_artifacts(parent, tmp, "compare")
    client.set_terminated(parent, "FINISHED")
    return table
