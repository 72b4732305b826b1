"""The search-space language of `configs/search_space.yaml`: per model, training-config keys ->
Optuna distributions, and the study's objective, sampler and pruner settings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
import yaml
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution

from mcgru.config import merge
from mcgru.platform import resources

PRUNERS = ("median", "hyperband", "none")
DIRECTIONS = ("minimize", "maximize")
PARAMETER_TYPES = ("int", "float", "categorical")


@dataclass(frozen=True)
class SearchSpace:
    """One model's search space and study settings, read from the search-space YAML."""

    model: str
    parameters: dict[str, BaseDistribution]  # training-config key -> Optuna distribution
    metric: str
    direction: str
    seed: int
    n_startup_trials: int
    pruner: dict[str, Any]
    source: str  # the YAML text it came from (logged with the study)


def _distribution(key: str, spec: Any) -> BaseDistribution:
    if not isinstance(spec, dict) or spec.get("type") not in PARAMETER_TYPES:
        raise ValueError(
            f"search space parameter {key!r}: needs a mapping with 'type' one of "
            f"{PARAMETER_TYPES}, got {spec!r}"
        )
    kind = spec["type"]
    options = {k: v for k, v in spec.items() if k != "type"}
    allowed = {"int": {"low", "high", "log", "step"}, "float": {"low", "high", "log", "step"},
               "categorical": {"choices"}}[kind]
    unknown = set(options) - allowed
    if unknown:
        raise ValueError(
            f"search space parameter {key!r}: unknown option(s) {sorted(unknown)} for type "
            f"{kind!r}; valid: {sorted(allowed)}"
        )
    try:
        if kind == "int":
            return IntDistribution(**options)
        if kind == "float":
            return FloatDistribution(**options)
        return CategoricalDistribution(options["choices"])
    except (TypeError, ValueError, KeyError) as err:
        raise ValueError(f"search space parameter {key!r}: {err}") from err


def load_search_space(model: str, path: str | Path | None = None) -> SearchSpace:
    """Read `model`'s section of a search-space YAML (default `tuning/search_space.yaml`).

    Raises `ValueError` naming the bad entry and the valid choices.
    """
    path = Path(path) if path is not None else resources.config_path("search_space.yaml")
    if not path.is_file():
        raise ValueError(f"search space file {str(path)!r} does not exist")
    text = path.read_text()
    document = yaml.safe_load(text) or {}
    if not isinstance(document, dict) or not isinstance(document.get("models"), dict):
        raise ValueError(f"search space {str(path)!r} must be a mapping with a 'models' section")
    models = document["models"]
    if model not in models:
        raise ValueError(
            f"model {model!r} has no section in search space {str(path)!r}; "
            f"valid: {sorted(models)}"
        )
    settings = merge(document.get("defaults") or {}, models[model] or {})
    unknown = set(settings) - {"objective", "sampler", "pruner", "parameters"}
    if unknown:
        raise ValueError(
            f"search space {str(path)!r}: unknown section(s) {sorted(unknown)}; "
            "valid: ['objective', 'parameters', 'pruner', 'sampler']"
        )
    parameters = {k: _distribution(k, v) for k, v in (settings.get("parameters") or {}).items()}
    if not parameters:
        raise ValueError(f"search space {str(path)!r}: model {model!r} has no parameters")
    objective = settings.get("objective") or {}
    direction = objective.get("direction", "minimize")
    if direction not in DIRECTIONS:
        raise ValueError(f"objective.direction {direction!r}; valid: {list(DIRECTIONS)}")
    pruner = dict(settings.get("pruner") or {"name": "none"})
    if pruner.get("name") not in PRUNERS:
        raise ValueError(f"pruner.name {pruner.get('name')!r}; valid: {list(PRUNERS)}")
    sampler = settings.get("sampler") or {}
    return SearchSpace(
        model=model,
        parameters=parameters,
        metric=objective.get("metric", "val/loss"),
        direction=direction,
        seed=int(sampler.get("seed", 0)),
        n_startup_trials=int(sampler.get("n_startup_trials", 10)),
        pruner=pruner,
        source=text,
    )


def suggest(trial: optuna.Trial, key: str, distribution: BaseDistribution) -> Any:
    if isinstance(distribution, IntDistribution):
        return trial.suggest_int(
            key, distribution.low, distribution.high, step=distribution.step, log=distribution.log
        )
    if isinstance(distribution, FloatDistribution):
        return trial.suggest_float(
            key, distribution.low, distribution.high, step=distribution.step, log=distribution.log
        )
    return trial.suggest_categorical(key, distribution.choices)


def make_pruner(settings: dict[str, Any], max_epochs: int) -> optuna.pruners.BasePruner:
    options = {k: v for k, v in settings.items() if k != "name"}
    try:
        if settings["name"] == "median":
            return optuna.pruners.MedianPruner(**options)
        if settings["name"] == "hyperband":
            return optuna.pruners.HyperbandPruner(
                **{"min_resource": 1, "max_resource": max_epochs, **options}
            )
    except TypeError as err:
        raise ValueError(f"pruner {settings['name']!r}: {err}") from err
    return optuna.pruners.NopPruner()
