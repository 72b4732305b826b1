"""The search-space language of `configs/search_space.yaml`: per model, training-config keys ->
Optuna distributions, the study's objective and sampler settings; per case, the rung ladder of
its successive halving (`Rung`) and the measured cost of an epoch."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import optuna
import yaml
from optuna.distributions import BaseDistribution, CategoricalDistribution, FloatDistribution, IntDistribution

from mcgru.config import merge
from mcgru.platform import resources

DIRECTIONS = ("minimize", "maximize")
PARAMETER_TYPES = ("int", "float", "categorical")


@dataclass(frozen=True)
class Rung:
    """One rung of successive halving: `configs` configurations (the default's among them), each
    trained from scratch for `epochs` epochs (its cosine compressed to them: `trainer.max_epochs`
    is the schedule's length); `epochs` None: the target preset's own `trainer.max_epochs`."""

    configs: int
    epochs: int | None = None

    def text(self) -> str:
        return f"{self.configs}" if self.epochs is None else f"{self.configs}x{self.epochs}"


def parse_rungs(items) -> tuple[Rung, ...]:
    """``["8x5", "4x15", "3"]`` (the CLI's ``--rungs``) or YAML ``[{configs: 8, epochs: 5}, ...]``
    as rungs; `ValueError` in one line for an entry of neither form."""
    rungs = []
    for item in items:
        if isinstance(item, dict) and set(item) <= {"configs", "epochs"} and "configs" in item:
            configs, epochs = item["configs"], item.get("epochs")
        elif isinstance(item, str) and re.fullmatch(r"\d+(x\d+)?", item):
            configs, _, epochs = item.partition("x")
            configs, epochs = int(configs), int(epochs) if epochs else None
        else:
            raise ValueError(f"rung {item!r}: give CONFIGSxEPOCHS (e.g. 8x5) or CONFIGS for the target rung "
                             "(YAML: {configs: 8, epochs: 5} or {configs: 3})")
        if not (isinstance(configs, int) and (epochs is None or isinstance(epochs, int))):
            raise ValueError(f"rung {item!r}: configs and epochs must be whole numbers")
        rungs.append(Rung(configs, epochs))
    return tuple(rungs)


def ladder_text(rungs) -> str:
    return " ".join(rung.text() for rung in rungs)


def check_ladder(rungs: tuple[Rung, ...], target_epochs: int, check_val_every: int) -> None:
    """`ValueError` in one line unless `rungs` is a ladder that ends at the target: at least one
    rung, configurations >= 1 and not growing, every rung but the last on fewer epochs than the
    next (each at least one validation, `check_val_every` epochs) and the last on the target's
    `target_epochs` (its epochs left out or equal to them)."""
    head = f"rung ladder {ladder_text(rungs) or '(empty)'!r}"
    if not rungs:
        raise ValueError(f"{head}: needs at least the target rung (e.g. '3')")
    if rungs[-1].epochs not in (None, target_epochs):
        raise ValueError(f"{head}: the last rung is the target, {target_epochs} epochs (trainer.max_epochs); "
                         f"leave its epochs out, got {rungs[-1].epochs}")
    counts = [rung.configs for rung in rungs]
    if min(counts) < 1 or any(later > earlier for earlier, later in zip(counts, counts[1:])):
        raise ValueError(f"{head}: configurations per rung must be >= 1 and not grow, got {counts}")
    epochs = [rung.epochs for rung in rungs[:-1]] + [target_epochs]
    if any(e is None for e in epochs) or any(later <= earlier for earlier, later in zip(epochs, epochs[1:])):
        raise ValueError(f"{head}: epochs must grow rung by rung up to the target's {target_epochs}, "
                         f"got {epochs}")
    if epochs[0] < check_val_every:
        raise ValueError(f"{head}: its first rung's {epochs[0]} epochs hold no validation "
                         f"(trainer.check_val_every_n_epoch = {check_val_every})")


@dataclass(frozen=True)
class SearchSpace:
    """One model's search space and study settings, read from the search-space YAML."""

    model: str
    parameters: dict[str, BaseDistribution]  # training-config key -> Optuna distribution
    metric: str
    direction: str
    seed: int
    n_startup_trials: int
    rungs: tuple[Rung, ...]  # the ladder, lowest rung first; the last is the target's own schedule
    epoch_s: float | None  # s per epoch of the case's recipe at the paper preset on the measuring machine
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


def load_search_space(model: str, path: str | Path | None = None, case: str | None = None) -> SearchSpace:
    """Read `model`'s section of a search-space YAML (default `configs/search_space.yaml`), merged
    over its `defaults` and under `case`'s section of `cases` (its rungs, epoch cost, parameters).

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
    cases = document.get("cases") or {}
    settings = merge(merge(document.get("defaults") or {}, models[model] or {}), cases.get(case) or {})
    valid = ["epoch_s", "objective", "parameters", "rungs", "sampler"]
    unknown = set(settings) - set(valid)
    if unknown:
        raise ValueError(f"search space {str(path)!r}: unknown section(s) {sorted(unknown)}; valid: {valid}")
    parameters = {k: _distribution(k, v) for k, v in (settings.get("parameters") or {}).items()}
    if not parameters:
        raise ValueError(f"search space {str(path)!r}: model {model!r} has no parameters")
    objective = settings.get("objective") or {}
    direction = objective.get("direction", "minimize")
    if direction not in DIRECTIONS:
        raise ValueError(f"objective.direction {direction!r}; valid: {list(DIRECTIONS)}")
    sampler = settings.get("sampler") or {}
    return SearchSpace(
        model=model,
        parameters=parameters,
        metric=objective.get("metric", "val/loss"),
        direction=direction,
        seed=int(sampler.get("seed", 0)),
        n_startup_trials=int(sampler.get("n_startup_trials", 10)),
        rungs=parse_rungs(settings.get("rungs") or [{"configs": 1}]),
        epoch_s=settings.get("epoch_s"),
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
