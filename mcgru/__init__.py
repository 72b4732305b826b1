"""mcgru: MC-GRU surrogate models for structural earthquake response (He & Zhang).

The Python API (docs/api.md): ``mcgru.load(run_id_or_checkpoint)`` -> a `Predictor`
(``.predict(ground_acceleration, dt, **structure)``, ``.predict_many(...)``) and
``mcgru.train(case, model=..., preset=..., **overrides)`` -> (run id, metrics). They are
imported on first use, so ``import mcgru`` does not import torch.
"""

__version__ = "0.1.0"
__all__ = ["load", "train", "Predictor", "Trained"]

_LAZY = {"load": "mcgru.api", "train": "mcgru.api", "Trained": "mcgru.api", "Predictor": "mcgru.prediction"}


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'mcgru' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(_LAZY[name]), name)


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
