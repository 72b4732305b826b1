"""The surrogate as Lightning trains it: the one LightningModule (`module`: network, scalers,
loss, metrics), the one LightningDataModule of every case (`datamodule`) and the checkpoints that
hold a trained one (`checkpoints`). Imported on first use: ``import mcgru.surrogate`` is light."""

__all__ = ["SurrogateModule", "CaseDataModule"]

_LAZY = {"SurrogateModule": "mcgru.surrogate.module", "CaseDataModule": "mcgru.surrogate.datamodule"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
