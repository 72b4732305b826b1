"""Networks, registered by name.

Every one is a plain `nn.Module` with

    __init__(hidden_size, num_layers, dropout, input_size=1, structure_size=2, output_size=1)
    forward(ground_motion [B, T, input_size], structure [B, structure_size]) -> [B, T, output_size]

(normalised inputs and displacement). Adding a model: one module, one `configs/models/<name>.yaml`
with its default keyword arguments, one entry in `_REGISTRY`.

`MODEL_NAMES` needs no torch (the commands' choices, `mcgru --help`); `MODELS` (name -> class)
and the classes import their modules, and so torch, on first use (PEP 562).
"""

from __future__ import annotations

import functools
import importlib
import inspect

# name -> (module under mcgru.models, class)
_REGISTRY = {
    "mcgru": ("mcgru", "MCGRU"),
    "gru": ("recurrent", "GRUNet"),
    "lstm": ("recurrent", "LSTMNet"),
    "gru_static": ("recurrent", "GRUStaticNet"),
    "lstm_static": ("recurrent", "LSTMStaticNet"),
}
MODEL_NAMES: tuple[str, ...] = tuple(_REGISTRY)
_CLASSES = {"MCGRU": "mcgru", "MCGRULayer": "mcgru", "RecurrentNet": "recurrent", "GRUNet": "recurrent",
            "LSTMNet": "recurrent", "GRUStaticNet": "recurrent", "LSTMStaticNet": "recurrent"}


@functools.cache
def _models() -> dict:
    return {name: getattr(importlib.import_module(f"mcgru.models.{module}"), cls)
            for name, (module, cls) in _REGISTRY.items()}


def __getattr__(name: str):
    if name == "MODELS":
        return _models()
    if name in _CLASSES:
        return getattr(importlib.import_module(f"mcgru.models.{_CLASSES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def model_kwargs(name: str) -> tuple[str, ...]:
    """Names of the keyword arguments model `name` accepts."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown model {name!r}; valid: {', '.join(MODEL_NAMES)}")
    parameters = inspect.signature(_models()[name].__init__).parameters
    return tuple(p for p in parameters if p != "self")


def build_model(name: str, **kwargs):
    """The network (an `nn.Module`) registered as `name`, built with `kwargs`.

    Raises:
        ValueError: unknown name or keyword (listing the valid ones), or an impossible size
            (hidden_size < 1, num_layers < 1, dropout outside [0, 1)), naming the argument.
    """
    valid = model_kwargs(name)
    unknown = sorted(set(kwargs) - set(valid))
    if unknown:
        raise ValueError(f"model {name!r} got unknown argument(s) {', '.join(unknown)}; "
                         f"valid: {', '.join(valid)}")
    return _models()[name](**kwargs)


__all__ = ["MODELS", "MODEL_NAMES", "build_model", "model_kwargs", *_CLASSES]
