"""Training configuration: YAML layers in `configs/`, merged and validated before any work.

Layers, later ones win:
`configs/train.yaml` (defaults; its keys are the schema) <- `configs/models/<model>.yaml` (the
`model` section) <- `configs/train/<case>.yaml` <- `configs/train/presets/<preset>.yaml` <-
`configs/tuned/<case>-<model>.yaml` (with `tuned=True`, written by the tuner) <- `key=value`
overrides (the value parsed as YAML). Every key is checked: unknown keys, wrong types and
out-of-range values raise `ValueError` naming the key and the valid choices.
"""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any, Callable, Iterable

import yaml
from lightning.pytorch.accelerators import AcceleratorRegistry
from lightning.pytorch.strategies import StrategyRegistry

from mcgru import resources
from mcgru.data.cases import CASES, GROUND_MOTION_SETS, PRESETS, fixed_structure_names
from mcgru.data.scaling import STRUCTURE_SCALINGS
from mcgru.lightning_module import SCHEDULERS
from mcgru.models import MODELS, build_model

PRECISIONS = ("32-true", "16-mixed", "bf16-mixed", "16-true", "bf16-true", "64-true", 16, 32, 64)

Check = Callable[[str, Any], None]


def _choice(options: Iterable) -> Check:
    options = tuple(options)

    def check(key, value):
        if value not in options:
            raise ValueError(f"{key} = {value!r} is not valid; valid: {', '.join(map(str, options))}")

    return check


def _number(kind: type, *, low=None, high=None, low_open=False, optional=False) -> Check:
    def check(key, value):
        if value is None and optional:
            return
        allowed = (int, float) if kind is float else (int,)
        if isinstance(value, bool) or not isinstance(value, allowed):
            raise ValueError(f"{key} must be {'a number' if kind is float else 'an integer'}"
                             f"{' or null' if optional else ''}, got {value!r}")
        if low is not None and (value <= low if low_open else value < low):
            raise ValueError(f"{key} must be {'>' if low_open else '>='} {low}, got {value!r}")
        if high is not None and value > high:
            raise ValueError(f"{key} must be <= {high}, got {value!r}")

    return check


def _text(optional=False) -> Check:
    def check(key, value):
        if not (isinstance(value, str) or (optional and value is None)):
            raise ValueError(f"{key} must be a string{' or null' if optional else ''}, got {value!r}")

    return check


def _flag(key, value):
    if not isinstance(value, bool):
        raise ValueError(f"{key} must be true or false, got {value!r}")


def _duration(key, value):
    if value is None or (isinstance(value, str) and re.fullmatch(r"\d{2}:\d{2}:\d{2}:\d{2}", value)):
        return
    raise ValueError(f"{key} must be null or a duration DD:HH:MM:SS (e.g. 00:01:30:00), got {value!r}")


def _devices(key, value):
    if value == "auto" or (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        return
    if isinstance(value, list) and value and all(isinstance(i, int) and i >= 0 for i in value):
        return
    raise ValueError(f"{key} must be 'auto', an integer >= 1 or a list of device indices, "
                     f"got {value!r}")


SCHEMA: dict[str, Any] = {
    "case": _choice(CASES),
    "seed": _number(int, low=0),
    "data": {
        "preset": _choice(PRESETS),
        "batch_size": _number(int, low=1),
        "num_workers": _number(int, low=0),
        "data_dir": _text(optional=True),
        "ground_motion_set": _choice(GROUND_MOTION_SETS),
        "fixed_structure": _text(optional=True),
        "sign_flip": _flag,
        "train_window": _number(int, low=1, optional=True),
        "structure_scaling": _choice(STRUCTURE_SCALINGS),
    },
    "optim": {
        "lr": _number(float, low=0, low_open=True),
        "weight_decay": _number(float, low=0),
        "scheduler": _choice(SCHEDULERS),
        "gradient_clip_val": _number(float, low=0, low_open=True, optional=True),
    },
    "trainer": {
        "max_epochs": _number(int, low=1),
        "patience": _number(int, low=1),
        "check_val_every_n_epoch": _number(int, low=1),
        "max_time": _duration,
        "accelerator": _choice(("auto", "gpu", *sorted(AcceleratorRegistry.available_accelerators()))),
        "devices": _devices,
        "strategy": _choice(("auto", *StrategyRegistry.available_strategies())),
        "precision": _choice(PRECISIONS),
        "log_every_n_steps": _number(int, low=1),
    },
    "tracking": {
        "tracking_uri": _text(),
        "artifact_location": _text(optional=True),
        "checkpoint_dir": _text(optional=True),
        "experiment": _text(),
    },
}
"""Validator per key; `model` is checked against the model's own defaults file instead."""


def _read(path: Path) -> dict:
    with open(path) as f:
        content = yaml.safe_load(f) or {}
    if not isinstance(content, dict):
        raise ValueError(f"{path} must hold a mapping, got {type(content).__name__}")
    return content


def _merge(base: dict, layer: dict, where: str = "") -> dict:
    """`base` updated by `layer` recursively; keys unknown to `base` are refused."""
    merged = copy.deepcopy(base)
    for key, value in layer.items():
        path = f"{where}.{key}" if where else key
        if key not in merged:
            raise ValueError(f"unknown config key {path!r}; valid keys"
                             f"{' under ' + where if where else ''}: {', '.join(sorted(merged))}")
        if isinstance(merged[key], dict):
            if not isinstance(value, dict):
                raise ValueError(f"{path} must be a mapping of {', '.join(sorted(merged[key]))}, "
                                 f"got {value!r}")
            merged[key] = _merge(merged[key], value, path)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


_EXPONENT_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$")


def parse_override(text: str) -> dict:
    """`"optim.lr=3e-4"` -> `{"optim": {"lr": 0.0003}}` (the value is parsed as YAML; `3e-4`,
    which YAML 1.1 reads as a string, is a float)."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"override {text!r} must look like key=value, e.g. optim.lr=3e-4")
    nested: Any = float(value) if _EXPONENT_FLOAT.match(value.strip()) else yaml.safe_load(value)
    for part in reversed(key.strip().split(".")):
        nested = {part: nested}
    return nested


def model_defaults(model: str) -> dict:
    """The model's default keyword arguments, from `configs/models/<model>.yaml`."""
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; valid: {', '.join(MODELS)}")
    defaults = _read(resources.config_path("models", f"{model}.yaml"))
    defaults.pop("name", None)
    return defaults


def load_config(case: str, model: str, preset: str = "paper", overrides: Iterable[str] = (),
                tuned: bool = False) -> dict:
    """The merged, validated training config of `case` x `model` at `preset`.

    Args:
        case: one of `mcgru.data.CASES`.
        model: one of `mcgru.models.MODELS`.
        preset: one of `mcgru.data.PRESETS` (data size and training length).
        overrides: `key=value` strings applied last (`--set`).
        tuned: apply `configs/tuned/<case>-<model>.yaml` (the tuner's best trial).

    Raises:
        ValueError: unknown case/model/preset/key, wrong type, out-of-range value, missing
            tuned file; the message names the key and what is valid.
    """
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; valid: {', '.join(CASES)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    config = _read(resources.config_path("train.yaml"))
    config["case"] = case
    config["model"] = {"name": model, **model_defaults(model)}
    config["data"]["preset"] = preset
    layers = [(resources.config_path("train", f"{case}.yaml"), False),
              (resources.config_path("train", "presets", f"{preset}.yaml"), False)]
    if tuned:
        layers.append((resources.TUNED_DIR / f"{case}-{model}.yaml", True))
    for path, required in layers:
        if path.exists():
            config = _merge(config, _read(path))
        elif required:
            raise ValueError(f"no tuned config {path}; run `mcgru tune {case} --model {model}` "
                             "first or leave out --tuned")
    return validate(apply_overrides(config, overrides))


def apply_overrides(config: dict, overrides: Iterable[str]) -> dict:
    """`config` with `key=value` strings applied (not validated: call `validate`)."""
    for text in overrides:
        config = _merge(config, parse_override(text))
    return config


def validate(config: dict) -> dict:
    """Check every key of a full config (also one read back from a run); returns it.

    Raises:
        ValueError: naming the first bad key and the valid choices.
    """
    _check_section(config, SCHEMA | {"model": None}, "")
    model = config["model"]
    name = model.get("name")
    if name not in MODELS:
        raise ValueError(f"model.name = {name!r} is not valid; valid: {', '.join(MODELS)}")
    defaults = model_defaults(name)
    for key, value in model.items():
        if key == "name":
            continue
        if key not in defaults:
            raise ValueError(f"unknown config key 'model.{key}'; valid keys under model: "
                             f"{', '.join(sorted(['name', *defaults]))}")
        default = defaults[key]
        if default is not None and type(value) is not type(default) and not (
            isinstance(default, float) and type(value) is int
        ):
            raise ValueError(f"model.{key} must be of type {type(default).__name__}, got {value!r}")
    try:
        build_model(name, **network_kwargs(config))
    except ValueError as err:  # impossible sizes
        raise ValueError(f"model: {err}") from None
    fixed = config["data"]["fixed_structure"]
    if fixed is not None:
        choices = fixed_structure_names(config["case"])
        if fixed not in choices:
            raise ValueError(f"data.fixed_structure = {fixed!r} is not valid for case "
                             f"{config['case']!r}; valid: {', '.join(choices) or 'none'}")
    return config


def _check_section(section: dict, schema: dict, where: str) -> None:
    if not isinstance(section, dict):
        raise ValueError(f"{where or 'config'} must be a mapping, got {section!r}")
    missing = sorted(set(schema) - set(section))
    if missing:
        raise ValueError(f"config misses {', '.join(f'{where}{m}' for m in missing)}")
    for key, value in section.items():
        if key not in schema:
            raise ValueError(f"unknown config key {where + key!r}; valid keys"
                             f"{' under ' + where[:-1] if where else ''}: "
                             f"{', '.join(sorted(schema))}")
        rule = schema[key]
        if isinstance(rule, dict):
            _check_section(value, rule, f"{where}{key}.")
        elif rule is not None:
            rule(where + key, value)


def network_kwargs(config: dict) -> dict:
    """Keyword arguments of `build_model` (the `model` section without `name`)."""
    return {k: v for k, v in config["model"].items() if k != "name"}


def flatten(config: dict, prefix: str = "") -> dict[str, Any]:
    """`{"optim": {"lr": 1e-3}}` -> `{"optim.lr": 1e-3}` (MLflow params)."""
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat
