"""The Python API: `load` a trained model and predict with it, `train` one.

``import mcgru`` stays light (no torch): `mcgru.load`, `mcgru.train` and `mcgru.Predictor`
import what they need when first used (`mcgru.__getattr__`). docs/api.md shows them at work.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

from mcgru.prediction import load

__all__ = ["load", "train", "Trained"]


class Trained(NamedTuple):
    """What `train` returns: the MLflow run's id (None on DDP ranks > 0) and its metrics
    (`mcgru.training.train`'s: ``val/loss``, ``test/mse`` m², ``test/mae`` m, ``test/r2``, ...)."""

    run_id: str | None
    metrics: dict[str, float]


def overrides_of(values: Mapping[str, Any]) -> list[str]:
    """``key=value`` overrides of keyword arguments, dotted (``**{"trainer.max_epochs": 2}``)
    or nested (``trainer={"max_epochs": 2}``): ``["trainer.max_epochs=2"]``."""
    from mcgru.config import flatten
    from mcgru.tuning.objective import config_value

    flat = flatten({key: value for key, value in values.items()})
    return [f"{key}={config_value(value)}" for key, value in flat.items()]


def train(case: str, model: str = "mcgru", preset: str = "paper", *, tuned: bool = False,
          config_files: Iterable[str | Path] = (), **overrides: Any) -> Trained:
    """Train ``model`` on ``case`` at ``preset`` (as ``mcgru train``), log one MLflow run and
    return its id and test metrics.

    Args:
        case: one of `mcgru.data.CASES`.
        model: one of `mcgru.models.MODEL_NAMES`.
        preset: one of `mcgru.data.PRESETS` (data size and training length).
        tuned: apply the tuned config of ``mcgru tune`` (``--tuned``).
        config_files: your own partial YAML configs (``--config``).
        overrides: config keys, dotted (``**{"optim.lr": 3e-4}``) or by section
            (``trainer={"max_epochs": 2}``, ``tracking={"tracking_uri": "sqlite:///runs/mlflow.db"}``);
            ValueError naming a bad key or value before anything runs.
    """
    from mcgru.config import load_config
    from mcgru.training import train as run

    config = load_config(case, model, preset, overrides_of(overrides), tuned=tuned, config_files=config_files)
    metrics = dict(run(config))
    return Trained(metrics.pop("run_id", None), metrics)
