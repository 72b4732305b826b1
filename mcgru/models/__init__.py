"""Networks, registered by name. Every one is a plain `nn.Module` with

    __init__(hidden_size, num_layers, dropout, input_size=1, structure_size=2, output_size=1)
    forward(ground_motion [B, T, input_size], structure [B, structure_size]) -> [B, T, output_size]

(normalised inputs and displacement). Adding a model: one module, one `configs/models/<name>.yaml`
with its default keyword arguments, one entry in `MODELS`.
"""

from __future__ import annotations

import inspect

from torch import nn

from mcgru.models.mcgru import MCGRU, MCGRULayer
from mcgru.models.recurrent import GRUNet, GRUStaticNet, LSTMNet, LSTMStaticNet, RecurrentNet

MODELS: dict[str, type[nn.Module]] = {
    "mcgru": MCGRU,
    "gru": GRUNet,
    "lstm": LSTMNet,
    "gru_static": GRUStaticNet,
    "lstm_static": LSTMStaticNet,
}


def model_kwargs(name: str) -> tuple[str, ...]:
    """Names of the keyword arguments model `name` accepts."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; valid: {', '.join(MODELS)}")
    parameters = inspect.signature(MODELS[name].__init__).parameters
    return tuple(p for p in parameters if p != "self")


def build_model(name: str, **kwargs) -> nn.Module:
    """The network registered as `name`, built with `kwargs`.

    Raises:
        ValueError: unknown name or keyword (listing the valid ones), or an impossible size
            (hidden_size < 1, num_layers < 1, dropout outside [0, 1)), naming the argument.
    """
    valid = model_kwargs(name)
    unknown = sorted(set(kwargs) - set(valid))
    if unknown:
        raise ValueError(f"model {name!r} got unknown argument(s) {', '.join(unknown)}; "
                         f"valid: {', '.join(valid)}")
    return MODELS[name](**kwargs)


__all__ = ["MODELS", "build_model", "model_kwargs", "MCGRU", "MCGRULayer", "RecurrentNet",
           "GRUNet", "LSTMNet", "GRUStaticNet", "LSTMStaticNet"]
