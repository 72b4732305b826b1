"""The one LightningModule of mcgru: loss, optimiser and metrics around an injected network.

The network (any `mcgru.models` entry) maps ground motion [B, T, 1] and structure [B, 2] to the
normalised displacement [B, T, 1]. The loss is the MSE on normalised data and the optimiser is
Adam, as in the paper (section 2.3); metrics are computed on the de-normalised displacement in
metres. Loss and metrics see the valid steps of each sample only (the batch's ``mask``: all
steps for SDOF cases, the column's histories up to the truncation drift). Every metric key of
the project is defined here, once.
"""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from lightning.pytorch.loggers import MLFlowLogger
from torch import nn
from torchmetrics import MeanAbsoluteError, MeanSquaredError, MetricCollection, R2Score

from mcgru.data import Scalers

TRAIN_LOSS = "train/loss"
VAL_LOSS = "val/loss"
VAL_MSE = "val/mse"
VAL_MAE = "val/mae"
VAL_R2 = "val/r2"
TEST_MSE = "test/mse"
TEST_MAE = "test/mae"
TEST_R2 = "test/r2"
TEST_CI_MEAN = "test/ci_mean"
TEST_CI_MEDIAN = "test/ci_median"
TEST_SAMPLES = "test/n_samples"
"""Metric keys (MLflow names, `train()`'s return keys)."""

STOP_REASON_TAG = "mcgru.stop_reason"
"""MLflow tag that `StopOnNonFiniteLoss` sets on the run when it stops training."""

SCHEDULERS = ("none", "cosine", "plateau")


class PooledR2(R2Score):
    """R² = 1 − RSS / TSS pooled over every value seen, at any scale (NaN for a constant target).

    torchmetrics' `R2Score` scores RSS or TSS within an absolute 1e-4 of zero as exactly 0
    (torchmetrics 1.x, "near constant targets"): displacements in metres have RSS of that size
    for any small or accurate subset, which silently became R² = 1.0. Same states, update and
    distributed reduction as `R2Score`; only the final formula differs.
    """

    def compute(self) -> torch.Tensor:
        tss = self.sum_squared_error - self.sum_error ** 2 / self.total
        return 1 - self.residual / tss


def r2_score(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """`PooledR2` of one set of values (any shape)."""
    metric = PooledR2()
    metric.update(prediction.flatten(), target.flatten())
    return metric.compute()


def displacement_metrics(prefix: str, *, sync: bool = True) -> MetricCollection:
    """MSE (m²), MAE (m) and R² pooled over every time step of every sample.

    Update with flat tensors: predicted and true displacement in metres, shape [N].
    `sync=False` for a one-process evaluation (no gather even if a process group is still up).
    """
    options = {"sync_on_compute": sync}
    return MetricCollection({"mse": MeanSquaredError(**options),
                             "mae": MeanAbsoluteError(**options), "r2": PooledR2(**options)},
                            prefix=f"{prefix}/")


def valid_steps(mask: torch.Tensor, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The valid steps (``mask`` [B, T, 1] True) of each tensor [B, T, 1], flattened; the whole
    tensors when every step is valid (SDOF cases: the same numbers, digit for digit, as
    without a mask)."""
    if bool(mask.all()):
        return tensors
    return tuple(tensor[mask] for tensor in tensors)


class SurrogateModule(pl.LightningModule):
    """Trains a response network with MSE on normalised displacement and Adam.

    Args:
        network: nn.Module, forward(ground_motion [B,T,1], structure [B,2]) -> [B,T,1].
        scalers: scaler state of the data (`dm.scalers`), to report metrics in metres; None
            takes it from the trainer's datamodule at `setup`. It travels in every checkpoint.
        lr: Adam learning rate.
        weight_decay: Adam weight decay (L2).
        scheduler: one of `SCHEDULERS`; "cosine" anneals over `max_epochs`, "plateau" halves the
            rate when `val/loss` stops improving for `plateau_patience` validations.
        max_epochs: length of the cosine schedule.
        plateau_patience: validations without improvement before "plateau" lowers the rate.
        sign_flip: negate the ground motion and the response of a random half of each training
            batch. Every simulator here starts at rest with a restoring force odd in the
            displacement (linear, Bouc-Wen, the symmetric column section), so x(−ẍg) = −x(ẍg)
            exactly and the flipped pair is a real sample: twice the records for free.
        train_window: train on the first ``train_window`` steps of each sample only (None: all).
            Every response starts at rest and depends on the ground motion up to its time only,
            so a prefix is an exact sample; the records start 1 s before 5 % Arias intensity, so
            the strong motion and the residual drift it leaves lie early. Each step then costs
            ``train_window / T`` of a full one; validation and test use the whole record.
    """

    def __init__(
        self,
        network: nn.Module,
        scalers: dict[str, torch.Tensor] | None = None,
        *,
        lr: float = 1e-3,
        weight_decay: float = 0.0,
        scheduler: str = "none",
        max_epochs: int = 1,
        plateau_patience: int = 5,
        sign_flip: bool = False,
        train_window: int | None = None,
    ):
        super().__init__()
        if scheduler not in SCHEDULERS:
            raise ValueError(f"scheduler {scheduler!r} unknown; valid: {', '.join(SCHEDULERS)}")
        self.network = network
        self.scaler_state = scalers
        self.lr, self.weight_decay = lr, weight_decay
        self.scheduler, self.max_epochs = scheduler, max_epochs
        self.plateau_patience = plateau_patience
        self.sign_flip = sign_flip
        if train_window is not None and (isinstance(train_window, bool) or not isinstance(train_window, int)
                                         or train_window < 1):
            raise ValueError(f"train_window must be an integer >= 1 or None, got {train_window!r}")
        self.train_window = train_window
        self.val_metrics = displacement_metrics("val")

    def setup(self, stage: str) -> None:
        if self.scaler_state is None:
            self.scaler_state = dict(self.trainer.datamodule.scalers)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["scalers"] = {k: v.detach().cpu() for k, v in self.scaler_state.items()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.scaler_state = checkpoint["scalers"]

    def _metres(self, response: torch.Tensor) -> torch.Tensor:
        """Normalised displacement (any shape) -> metres, flattened on this device."""
        scalers = Scalers.from_state(self.scaler_state)
        return scalers.denormalize("response", response.float()).flatten()

    def forward(self, ground_motion: torch.Tensor, structure: torch.Tensor) -> torch.Tensor:
        """Normalised displacement [B, T, 1] from normalised inputs [B, T, 1] and [B, 2]."""
        return self.network(ground_motion, structure)

    def _loss(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(MSE over the valid steps, prediction [B, T, 1])."""
        prediction = self(batch["ground_motion"], batch["structure"])
        return nn.functional.mse_loss(*valid_steps(batch["mask"], prediction, batch["response"])), prediction

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        if self.train_window is not None:  # [B, T, 1] -> [B, train_window, 1]
            batch = {**batch, **{key: batch[key][:, :self.train_window]
                                 for key in ("ground_motion", "response", "mask")}}
        if self.sign_flip:
            response = batch["response"]
            sign = torch.randint(0, 2, (len(response), 1, 1), device=response.device) * 2 - 1  # [B, 1, 1]
            batch = {**batch, "ground_motion": batch["ground_motion"] * sign, "response": response * sign}
        loss, _ = self._loss(batch)
        self.log(TRAIN_LOSS, loss, on_step=False, on_epoch=True, sync_dist=True,
                 batch_size=len(batch["response"]))
        return loss

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        loss, prediction = self._loss(batch)
        batch_size = len(batch["response"])
        self.log(VAL_LOSS, loss, on_epoch=True, sync_dist=True, prog_bar=True,
                 batch_size=batch_size)
        prediction, target = valid_steps(batch["mask"], prediction, batch["response"])
        self.val_metrics.update(self._metres(prediction), self._metres(target))
        self.log_dict(self.val_metrics, on_epoch=True, batch_size=batch_size)

    def configure_optimizers(self):
        optimizer = torch.optim.Adam(self.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        if self.scheduler == "cosine":
            cosine = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=self.max_epochs)
            return {"optimizer": optimizer, "lr_scheduler": cosine}
        if self.scheduler == "plateau":
            plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(
                optimizer, factor=0.5, patience=self.plateau_patience
            )
            # stepped after each validation, which may run every n-th epoch only
            every = self.trainer.check_val_every_n_epoch if self._trainer is not None else 1
            return {"optimizer": optimizer,
                    "lr_scheduler": {"scheduler": plateau, "monitor": VAL_LOSS, "frequency": every}}
        return optimizer


class NonFiniteLossError(FloatingPointError):
    """Raised by `StopOnNonFiniteLoss` on every rank at once."""


class StopOnNonFiniteLoss(pl.Callback):
    """Stops training at once when `train/loss` becomes NaN or inf on any rank.

    The decision is reduced over ranks, so every rank raises `NonFiniteLossError` in the same
    step (none is left waiting in a collective) before another validation or checkpoint can
    see the broken weights: the checkpoints written so far, the best one among them, stay.
    The run's MLflow tag `STOP_REASON_TAG` carries the message back to the caller (also from
    spawned DDP processes, whose exceptions reach the caller wrapped).
    """

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        loss = outputs["loss"] if isinstance(outputs, dict) else outputs
        bad = not bool(torch.isfinite(loss.detach()).all())
        if not trainer.strategy.reduce_boolean_decision(bad, all=False):
            return
        message = (f"{TRAIN_LOSS} became non-finite ({float(loss):g}) at epoch "
                   f"{trainer.current_epoch}, batch {batch_idx}; training stopped, the best "
                   f"checkpoint so far is kept (lower optim.lr or set optim.gradient_clip_val)")
        logger = trainer.logger
        if trainer.is_global_zero and isinstance(logger, MLFlowLogger):
            logger.experiment.set_tag(logger.run_id, STOP_REASON_TAG, message)
        raise NonFiniteLossError(message)
