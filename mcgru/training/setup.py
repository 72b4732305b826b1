"""`setup(config)`: what one training is made of, before anything runs: the store its run goes to,
the Lightning Trainer (its processes, callbacks and checkpoints), the case's datamodule and the
module sized by the datamodule's signature.

`data.batch_size` is the effective batch, the samples of one optimiser step over all processes;
each of the trainer's processes loads `Setup.batch_per_process` of them (`mcgru.training.processes`).
"""

from __future__ import annotations

import dataclasses
import sys

import lightning.pytorch as pl
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint

from mcgru import tracking
from mcgru.config import Config
from mcgru.evaluation.metrics import VAL_LOSS
from mcgru.platform import terminal
from mcgru.surrogate import checkpoints
from mcgru.surrogate.datamodule import CaseDataModule
from mcgru.surrogate.module import StopOnNonFiniteLoss, SurrogateModule
from mcgru.training import memory, processes, progress
from mcgru.training.signals import StopOnSignal

LAST_CHECKPOINT = "last.ckpt"
"""The checkpoint of every epoch, which ``--resume`` continues from."""


@dataclasses.dataclass
class Setup:
    """One training, made and not started: ``best`` keeps the checkpoint of the lowest
    `val/loss`, ``latest`` the last epoch's (`LAST_CHECKPOINT`); their folder is the run's,
    set once the run is open (`mcgru.training.run`)."""

    config: Config
    store: tracking.Store
    trainer: pl.Trainer
    datamodule: CaseDataModule
    module: SurrogateModule
    best: ModelCheckpoint
    latest: ModelCheckpoint

    @property
    def leader(self) -> bool:
        """Whether this process is global rank 0, which alone opens, logs and finishes the run.
        Lightning knows the rank before fitting, however the process was started (its own DDP
        launcher, torchrun on each node, SLURM, ddp_spawn's parent)."""
        return self.trainer.global_rank == 0

    @property
    def batch_per_process(self) -> int:
        return self.datamodule.batch_per_process


def datamodule(config: Config, *, scalers=None, batch_per_process: int | None = None, **fields) -> CaseDataModule:
    """The case's datamodule of ``config`` (``scalers`` of a trained module skip fitting;
    ``batch_per_process``: each process's share of ``data.batch_size``; keyword ``fields``
    replace fields of its `data` section, e.g. ``ground_motion_set="nearfield"``)."""
    return CaseDataModule(config.case, config.data, seed=config.seed, scalers=scalers,
                          batch_per_process=batch_per_process, **fields)


def setup(config: Config, *, extra_callbacks=(), run_name: str | None = None) -> Setup:
    """The `Setup` of a validated ``config``; ``extra_callbacks`` join the trainer's (e.g. Optuna's
    pruning callback); ``run_name`` leads each epoch line. Builds no data and opens no run.

    Raises:
        ValueError: ``data.batch_size`` does not split over the trainer's processes.
    """
    terminal.quiet()  # one Lightning banner per process, here too (tuner workers, scripts)
    memory.keep_freed_memory()  # each step reuses the last one's blocks (mcgru.training.memory)
    store = tracking.Store.from_config(config)
    pl.seed_everything(config.seed, workers=True, verbose=False)
    # the folders of both ModelCheckpoints are set on global rank 0 once its run is open; rank 0
    # alone writes checkpoints, and Lightning broadcasts its folder to every rank when fitting starts
    best = ModelCheckpoint(filename="best-{epoch}", monitor=VAL_LOSS, mode="min", save_top_k=1)
    # every epoch, for --resume (save_last=True writes only when the best improves, Lightning 2.6)
    latest = ModelCheckpoint(filename=LAST_CHECKPOINT.removesuffix(".ckpt"), monitor=None, save_top_k=1,
                             enable_version_counter=False)
    on_terminal = sys.stderr.isatty()  # the bar on a terminal; one line per epoch on stdout always
    trainer = pl.Trainer(
        **{**config.trainer.trainer_kwargs(), **processes.trainer_layout(config.trainer, config.data.batch_size)},
        logger=False,
        plugins=[checkpoints.AtomicCheckpointIO()],
        callbacks=[best, latest, EarlyStopping(VAL_LOSS, patience=config.trainer.patience),
                   StopOnNonFiniteLoss(), StopOnSignal(), memory.KeepFreedMemory(),
                   *progress.callbacks(bar=on_terminal, label=run_name),
                   *extra_callbacks],
        default_root_dir=store.checkpoint_dir, enable_model_summary=False,
        enable_progress_bar=on_terminal)
    dm = datamodule(config, batch_per_process=processes.batch_per_process(config.data.batch_size, trainer.world_size))
    return Setup(config, store, trainer, dm, SurrogateModule.from_config(config, dm.signature), best, latest)
