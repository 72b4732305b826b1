"""The training configuration: one typed schema, YAML layers over it, validated once.

`Config` and its sections are pydantic models: each field is a key with its type, default and
range, and a section is what its user's constructor takes (`DataConfig` ->
`mcgru.data.CaseDataModule`, `OptimConfig` and the model -> `mcgru.surrogate.module.SurrogateModule`,
`TrainerConfig.trainer_kwargs()` -> `lightning.pytorch.Trainer` as they are). Adding a Trainer
option is one field of `TrainerConfig`: YAML, ``--set trainer.<name>=``, the CLI flag
``--<name>`` (`cli_trainer_flags`), the MLflow params and the Trainer all follow from it; the
README lists them by hand (tests/test_cli.py compares). Other Trainer keys are refused. The
model section is made from the network's own keyword arguments (`model_schema`).

Layers, later ones win, each a partial YAML mapping: the schema's defaults <-
`configs/models/<model>.yaml` (the `model` section) <- `configs/train/<case>.yaml` (optional) <-
`configs/train/presets/<preset>.yaml` <- the case's own settings for that preset (the
``presets: {<preset>: ...}`` section of `configs/train/<case>.yaml`) <- when the config trains on
one fixed structure (`data.fixed_structure`, the GRU/LSTM baselines), that preset's
``fixed_structure:`` settings <- the user's own files (``--config FILE``) <-
the tuned config `<home>/tuned/<case>-<model>-<preset>.yaml` (``--tuned``, written by `mcgru tune`,
`mcgru.platform.home`)
<- ``key=value`` overrides (the value parsed as YAML). Unknown keys, wrong types and values out
of range raise `ValueError` naming the key, the bad value and what is valid, before any work.
"""

from __future__ import annotations

import copy
import functools
import inspect
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any, ClassVar, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, SerializeAsAny, ValidationError, create_model, field_validator

from mcgru.data.cases import CASES, GROUND_MOTION_SETS, PRESETS, fixed_structure_names
from mcgru.models import MODEL_NAMES
from mcgru.platform import home, masking, resources
from mcgru.simulate.signature import SCALINGS

PRECISIONS = ("32-true", "16-mixed", "bf16-mixed", "16-true", "bf16-true", "64-true", 16, 32, 64)
SCHEDULERS = ("none", "cosine", "plateau")
INTERVAL_METHODS = ("scaled", "split")
"""How a band's step width is scaled (`mcgru.evaluation.intervals`): by the prediction's envelope
(the default), or one width per response."""
_DURATION = re.compile(r"\d{2}:\d{2}:\d{2}:\d{2}")


def _one_of(values) -> Any:
    return Literal.__getitem__(tuple(values))


class Section(BaseModel):
    """A config section: unknown keys refused, no silent type conversion (an int may be a float)."""

    model_config = ConfigDict(extra="forbid", strict=True, validate_assignment=True)


class DataConfig(Section):
    """`data`: the case's dataset and its loaders (`mcgru.data.CaseDataModule`)."""

    preset: _one_of(PRESETS) = "paper"
    batch_size: int = Field(64, ge=1)  # one optimiser step's samples, over all processes (mcgru.training.processes)
    num_workers: int = Field(0, ge=0)
    data_dir: str | None = None  # None: $MCGRU_DATA_DIR, else ./data
    ground_motion_set: _one_of(GROUND_MOTION_SETS) = "farfield"  # the test records
    fixed_structure: str | None = None  # a case's fixed structure (baseline) for the GRU/LSTM baselines
    sign_flip: bool = False  # train on (-ground motion, -response) too: exact from rest
    train_window: int | None = Field(None, ge=1)  # train on the first N steps (exact from rest)
    train_window_epochs: int | None = Field(None, ge=0)  # epochs on train_window, then whole records (None: all)
    structure_scaling: Union[_one_of(SCALINGS), None] = None  # features (or their logs) to [-1, 1]; None: as declared

    @field_validator("data_dir", mode="before")
    @classmethod
    def _path(cls, value):
        return os.fspath(value) if isinstance(value, os.PathLike) else value


class OptimConfig(Section):
    """`optim`: Adam on the MSE of the normalised displacement (paper section 2.3) and its schedule."""

    lr: float = Field(1e-3, gt=0)
    weight_decay: float = Field(0.0, ge=0)
    scheduler: _one_of(SCHEDULERS) = "none"  # cosine over max_epochs; plateau halves lr on val/loss
    plateau_patience: int = Field(10, ge=1)  # validations without improvement before plateau acts


class TrainerConfig(Section):
    """`trainer`: the `lightning.pytorch.Trainer` options that a user sets, passed as they are
    (`trainer_kwargs`), and ``patience`` of the EarlyStopping on val/loss.

    Only these: mcgru sets the callbacks, the logger, the checkpointing and the progress bar
    itself, and splits ``data.batch_size`` over the processes (`mcgru.training.processes`), which options
    such as ``accumulate_grad_batches`` or ``limit_train_batches`` would silently change; any
    other key is refused, naming these (`unknown_key`).
    """

    patience: int = Field(30, ge=1)  # EarlyStopping, counted in validations
    max_epochs: int = Field(300, ge=1)
    check_val_every_n_epoch: int = Field(1, ge=1)
    max_time: str | None = None  # DD:HH:MM:SS; stops at the first batch past it, tests the best checkpoint
    accelerator: str = "auto"
    # auto: one DDP process per core on a CPU (mcgru.training.processes)
    devices: Union[Literal["auto"], int, list[int]] = "auto"
    num_nodes: int = Field(1, ge=1)  # machines of a multi-node run (torchrun, SLURM)
    strategy: str = "auto"  # ddp | ddp_spawn for several devices or CPU processes (auto: mcgru.training.processes)
    precision: _one_of(PRECISIONS) = "32-true"
    gradient_clip_val: float | None = Field(None, gt=0)
    log_every_n_steps: int = Field(10, ge=1)

    NOT_TRAINER_OPTIONS: ClassVar[tuple[str, ...]] = ("patience",)

    def trainer_kwargs(self) -> dict:
        """Keyword arguments of `lightning.pytorch.Trainer`: every field but `NOT_TRAINER_OPTIONS`."""
        return self.model_dump(exclude=set(self.NOT_TRAINER_OPTIONS))

    @staticmethod
    def unknown_key(key: str) -> str:
        """Why ``trainer.<key>`` is refused: a Lightning Trainer option that mcgru does not pass
        on (checked against the Trainer's signature), or no option at all."""
        from lightning.pytorch import Trainer

        if key in inspect.signature(Trainer.__init__).parameters:
            return f"{key} is a Lightning Trainer option that mcgru does not pass on"
        return f"{key} is no option of mcgru's trainer section nor of Lightning's Trainer"

    @field_validator("max_time")
    @classmethod
    def _duration(cls, value):
        if value is not None and not _DURATION.fullmatch(value):
            raise ValueError("must be null or a duration DD:HH:MM:SS (e.g. 00:01:30:00)")
        return value

    @field_validator("accelerator")
    @classmethod
    def _accelerator(cls, value):
        from lightning.pytorch.accelerators import AcceleratorRegistry

        return _registered(value, ("auto", "gpu", *sorted(AcceleratorRegistry.available_accelerators())))

    @field_validator("strategy")
    @classmethod
    def _strategy(cls, value):
        from lightning.pytorch.strategies import StrategyRegistry

        return _registered(value, ("auto", *StrategyRegistry.available_strategies()))

    @field_validator("devices")
    @classmethod
    def _devices(cls, value):
        if isinstance(value, int) and value < 1 or isinstance(value, list) and (not value or min(value) < 0):
            raise ValueError("must be 'auto', an integer >= 1 or a list of device indices")
        return value


def _registered(value: str, choices) -> str:
    if value not in choices:
        raise ValueError(f"is not valid; valid: {', '.join(choices)}")
    return value


class TrackingConfig(Section):
    """`tracking`: where runs, artifacts and resumable checkpoints go (`mcgru.tracking.Store`);
    the defaults are the home's (`mcgru.platform.home`), found when the config is made."""

    # $MLFLOW_TRACKING_URI, else sqlite:///<home>/mlruns/mlflow.db; or http://server:5000
    tracking_uri: str = Field(default_factory=home.tracking_uri)
    artifact_location: str | None = None  # None: <folder of the sqlite file>/artifacts
    checkpoint_dir: str | None = None  # None: <folder of the sqlite file (a server: <home>/mlruns)>/checkpoints
    experiment: str = "mcgru"
    # how long a training retries a tracking server that does not answer: its run's opening, its final writes
    # (mcgru.tracking.outbox), s
    server_wait_s: float = Field(300.0, ge=0)


@functools.cache
def model_schema(name: str) -> type[Section]:
    """The `model` section of network ``name``: its ``name`` and the keyword arguments that
    `configs/models/<name>.yaml` exposes, typed by the network's constructor, defaulted by the file."""
    from mcgru.models import MODELS

    if name not in MODEL_NAMES:
        raise ValueError(f"unknown model {name!r}; valid: {', '.join(MODEL_NAMES)}")
    defaults = _read(resources.config_path("models", f"{name}.yaml"))
    parameters = inspect.signature(MODELS[name].__init__).parameters
    unknown = sorted(set(defaults) - set(parameters))
    if unknown:
        raise ValueError(f"configs/models/{name}.yaml: {', '.join(unknown)} are not arguments of {name}")
    fields = {key: (parameters[key].annotation, value) for key, value in defaults.items()}
    return create_model(f"ModelConfig_{name}", __base__=Section, name=(Literal[name], name), **fields)


class IntervalConfig(Section):
    """`intervals`: the prediction band every training calibrates on its validation structures
    (`mcgru.evaluation.intervals`)."""

    level: float = Field(0.9, gt=0, lt=1)  # nominal level: 0.9 logs test/coverage_90, ..._lo/_hi at 90 %
    method: _one_of(INTERVAL_METHODS) = INTERVAL_METHODS[0]


class Config(Section):
    """A whole training config: the case, the seed and one typed section per concern."""

    case: _one_of(CASES)
    seed: int = Field(0, ge=0)
    model: SerializeAsAny[Section]  # the network's own section, `model_schema`
    data: DataConfig = DataConfig()
    optim: OptimConfig = OptimConfig()
    trainer: TrainerConfig = TrainerConfig()
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)  # made per config: the home may differ
    intervals: IntervalConfig = IntervalConfig()

    @property
    def network_kwargs(self) -> dict:
        """Keyword arguments of `build_model` (the `model` section without `name`)."""
        return self.model.model_dump(exclude={"name"})

    def to_dict(self) -> dict:
        """Plain containers, secrets included: what the commands use (`public_dict` is what they show)."""
        return self.model_dump()

    def public_dict(self) -> dict:
        """`to_dict` with every credential masked (`mcgru.platform.masking`): what a run's `config.yaml`
        holds, what a checkpoint stores, what ``--print-config`` prints."""
        return masking.masked_values(self.to_dict())

    def flat(self) -> dict[str, Any]:
        """``{"optim.lr": 1e-3, ...}`` of `public_dict`: the MLflow params."""
        return flatten(self.public_dict())


def section(schema: type[Section], raw: dict) -> Section:
    """``schema`` validated from ``raw``, a ValueError of one line (key, value, what is valid)."""
    try:
        return schema.model_validate(raw)
    except ValidationError as err:
        raise ValueError(_message(err, "")) from None


def validate(raw: dict) -> Config:
    """A `Config` from plain containers (a merged YAML, a run's `config.yaml`).

    Raises:
        ValueError: naming the first bad key, its value and what is valid.
    """
    if not isinstance(raw, dict):
        raise ValueError(f"a config must be a mapping, got {raw!r}")
    raw = copy.deepcopy(raw)
    model = raw.get("model")
    if not isinstance(model, dict) or "name" not in model:
        raise ValueError(f"config misses model.name; valid: {', '.join(MODEL_NAMES)}")
    if model["name"] not in MODEL_NAMES:
        raise ValueError(f"model.name = {model['name']!r} is not valid; valid: {', '.join(MODEL_NAMES)}")
    schema = model_schema(model["name"])
    try:
        raw["model"] = schema.model_validate(model)
        config = Config.model_validate(raw)
    except ValidationError as err:
        raise ValueError(_message(err, "model." if not isinstance(raw["model"], Section) else "")) from None
    from mcgru.models import build_model

    try:
        build_model(config.model.name, **config.network_kwargs)
    except ValueError as err:  # impossible sizes
        raise ValueError(f"model: {err}") from None
    fixed = config.data.fixed_structure
    if fixed is not None and fixed not in fixed_structure_names(config.case):
        choices = fixed_structure_names(config.case)
        raise ValueError(f"data.fixed_structure = {fixed!r} is not valid for case {config.case!r}; "
                         f"valid: {', '.join(choices) or 'none'}")
    return config


def _message(err: ValidationError, prefix: str) -> str:
    """One line for the first error: key, value, what is valid."""
    error = err.errors()[0]
    key = prefix + ".".join(str(part) for part in error["loc"] if not isinstance(part, int)
                            and part not in ("literal['auto']", "int", "list[int]"))
    if error["type"] == "extra_forbidden":
        where, _, name = key.rpartition(".")
        why = f" ({TrainerConfig.unknown_key(name)})" if where == "trainer" else ""
        return f"unknown config key {key!r}{why}; valid keys{' under ' + where if where else ''}: {_keys(where, err)}"
    if error["type"] == "missing":
        return f"config misses {key}"
    message = error["msg"].removeprefix("Value error, ")
    return f"{key} = {error.get('input')!r}: {message}"


def _keys(where: str, err: ValidationError) -> str:
    schema = {"": Config, "data": DataConfig, "optim": OptimConfig, "trainer": TrainerConfig,
              "tracking": TrackingConfig, "intervals": IntervalConfig}.get(where)
    if schema is None and where == "model":
        schema = model_schema(err.title.removeprefix("ModelConfig_"))
    return ", ".join(sorted(schema.model_fields)) if schema else "?"


def _read(path: Path) -> dict:
    with open(path) as f:
        content = yaml.safe_load(f) or {}
    if not isinstance(content, dict):
        raise ValueError(f"{path} must hold a mapping, got {type(content).__name__}")
    return content


def merge(base: dict, layer: dict) -> dict:
    """``base`` updated by ``layer``, recursively into mappings (the schema checks the keys)."""
    merged = copy.deepcopy(base)
    for key, value in layer.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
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
    return nest(key.strip(), float(value) if _EXPONENT_FLOAT.match(value.strip()) else yaml.safe_load(value))


def nest(dotted: str, value: Any) -> dict:
    """``nest("optim.lr", 3e-4)`` -> ``{"optim": {"lr": 3e-4}}``."""
    for part in reversed(dotted.split(".")):
        value = {part: value}
    return value


def apply_overrides(config: Config | dict, overrides: Iterable[str]) -> Config:
    """``config`` with ``key=value`` strings applied, validated again."""
    raw = config.to_dict() if isinstance(config, Config) else config
    for text in overrides:
        raw = merge(raw, parse_override(text))
    return validate(raw)


def load_config(case: str, model: str, preset: str = "paper", overrides: Iterable[str] = (),
                tuned: bool | str = False, config_files: Iterable[str | Path] = ()) -> Config:
    """The merged, validated training config of ``case`` x ``model`` at ``preset``.

    Args:
        case: one of `mcgru.data.CASES`.
        model: one of `mcgru.models.MODEL_NAMES`.
        preset: one of `mcgru.data.PRESETS` (data size and training length).
        overrides: ``key=value`` strings applied last (``--set``).
        tuned: apply the tuned config `<home>/tuned/<case>-<model>-<preset>.yaml` (`mcgru.platform.home`)
            of the study on ``preset`` (True), or on the preset named (e.g. ``"quick"``).
        config_files: the user's own partial YAML configs, after the preset (``--config``).

    Raises:
        ValueError: unknown case/model/preset/key, wrong type, out-of-range value, missing
            file; the message names the key and what is valid.
    """
    if case not in CASES:
        raise ValueError(f"unknown case {case!r}; valid: {', '.join(CASES)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    raw = {"case": case, "model": model_schema(model)().model_dump(), "data": {"preset": preset}}
    case_file = resources.config_path("train", f"{case}.yaml")
    case_layer = _read(case_file) if case_file.exists() else {}  # a user's case may have none
    case_presets = case_layer.pop("presets", None) or {}
    if not isinstance(case_presets, dict) or set(case_presets) - set(PRESETS):
        raise ValueError(f"configs/train/{case}.yaml: `presets` must map preset names "
                         f"({', '.join(PRESETS)}) to partial configs, got {case_presets!r}")
    case_preset = dict(case_presets.get(preset) or {})
    fixed_layer = case_preset.pop("fixed_structure", None) or {}
    layers = [case_layer, _read(resources.config_path("train", "presets", f"{preset}.yaml")), case_preset]
    later = []
    for path in map(Path, config_files):
        if not path.exists():
            raise ValueError(f"--config {path}: no such file")
        later.append(_read(path))
    if tuned:
        later.append(_read(tuned_config(case, model, preset if tuned is True else tuned)))
    overrides = tuple(overrides)
    config = apply_overrides(functools.reduce(merge, [raw, *layers, *later]), overrides)
    if fixed_layer and config.data.fixed_structure:  # one structure's few samples: its own schedule
        config = apply_overrides(functools.reduce(merge, [raw, *layers, fixed_layer, *later]), overrides)
    return config


TUNED_DEFAULT_WINS = "# The default wins at the target"
"""The first line of a tuned config whose study found nothing better than the default there
(`mcgru.tuning.results.write_tuned_config`); `mcgru train --tuned` says so."""


def tuned_config(case: str, model: str, study_preset: str) -> Path:
    """The tuned config of the study of ``case`` x ``model`` on ``study_preset`` (`mcgru.platform.home.tuned_path`).

    Raises:
        ValueError: no such preset, or no such file: naming the path, the command that writes it
            and the tuned configs of other presets there are.
    """
    if study_preset not in PRESETS:
        raise ValueError(f"unknown preset {study_preset!r} of a tuned config; valid: {', '.join(PRESETS)}")
    path = home.tuned_path(case, model, study_preset)
    if not path.is_file():
        others = [p for p in PRESETS if p != study_preset and home.tuned_path(case, model, p).is_file()]
        raise ValueError(
            f"no tuned config {path}: `make tune CASE={case} MODEL={model} PRESET={study_preset}` writes it"
            + (f"; tuned on {', '.join(others)} instead: --tuned {others[0]} (make train ... TUNED={others[0]})"
               if others else "") + "; or leave out --tuned")
    return path


def cli_trainer_flags() -> tuple[str, ...]:
    """The ``trainer`` keys that the training commands take as flags ``--<key>``
    (= ``--set trainer.<key>=...``): every field of `TrainerConfig`."""
    return tuple(TrainerConfig.model_fields)


def flatten(config: dict, prefix: str = "") -> dict[str, Any]:
    """`{"optim": {"lr": 1e-3}}` -> `{"optim.lr": 1e-3}` (MLflow params)."""
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def print_config(config: Config) -> str:
    """The merged, validated config as YAML, credentials masked (``--print-config``)."""
    return yaml.safe_dump(config.public_dict(), sort_keys=False)
