"""Training, in three steps: `setup` makes the trainer, the datamodule, the module and the store
of a config (`mcgru.training.setup`); `fit` opens the run and fits (`mcgru.training.run`);
`finish` tests and publishes the results to the run, and `sync` later logs what could not be
(`mcgru.training.publish`). `train` does all three. Beside them: how a fit spreads over processes
(`processes`), its progress lines (`progress`), its memory (`memory`) and its signals (`signals`).
"""

from mcgru.config import load_config
from mcgru.training.publish import calibrated_band, exported_checkpoint, finish, sync
from mcgru.training.run import TAG_LAYOUT, fit, train
from mcgru.training.setup import LAST_CHECKPOINT, Setup, datamodule, setup
from mcgru.training.signals import Interrupted

__all__ = ["train", "setup", "fit", "finish", "sync", "calibrated_band", "Setup", "datamodule", "exported_checkpoint",
           "load_config", "Interrupted", "LAST_CHECKPOINT", "TAG_LAYOUT"]
