"""The one LightningModule of mcgru: the network, its data scalers, loss, optimiser and metrics.

`SurrogateModule` builds its network (any `mcgru.models` entry) from the `model` section, sized
by the case's `mcgru.simulate.Signature` (``structure_size`` = its features F, ``output_size`` =
its responses R: the head predicts every response), saves its hyper-parameters (plain
containers, the signature included: names, units, scalings, the drift, the model options), and
holds the data's `Scalers` and training ranges as buffers, so a Lightning checkpoint alone
rebuilds a model that predicts in the responses' units and knows what it was trained on
(`mcgru.surrogate.checkpoints.load_module`, which reads a checkpoint as data). The network
maps ground motion [B, T, 1] and structure [B, F] to the normalised responses [B, T, R]. The
loss is the MSE on normalised data and the optimiser Adam, as in the paper (section 2.3);
metrics are in physical units (`mcgru.evaluation.metrics`). Loss and metrics see the valid
steps of each sample only (the batch's ``mask``). ``test_step`` collects an
`mcgru.evaluation.Evaluation`; ``predict_step`` maps physical inputs to physical responses.
"""

from __future__ import annotations

import lightning.pytorch as pl
import numpy as np
import torch
from torch import nn

from mcgru.config import OptimConfig, section
from mcgru.data.scaling import Scalers
from mcgru.evaluation import Evaluation
from mcgru.evaluation.intervals import Calibration
from mcgru.evaluation.metrics import (
    TRAIN_LOSS,
    VAL_LOSS,
    SubsetR2,
    displacement_metrics,
    masked_pearson,
    val_r2_key,
    valid_steps,
)
from mcgru.models import build_model
from mcgru.simulate import Signature
from mcgru.tracking.outbox import BufferedLogger

STOP_REASON_TAG = "mcgru.stop_reason"
"""MLflow tag that `StopOnNonFiniteLoss` sets on the run when it stops training."""

OLD_CHECKPOINT = ("was written by an older mcgru: it does not say what its network takes and gives (the "
                  "hyper-parameter 'signature'); train the model again")


class SurrogateModule(pl.LightningModule):
    """Trains a response network with MSE on normalised displacement and Adam.

    Args:
        model: the `model` section (``name`` and the network's keyword arguments), a mapping or
            its `mcgru.config` object.
        optim: the `optim` section (`mcgru.config.OptimConfig` or a mapping); "cosine" anneals
            over ``max_epochs``, "plateau" halves the rate when `val/loss` stops improving for
            ``plateau_patience`` validations.
        sign_flip: negate the ground motion and the response of a random half of each training
            batch. Every simulator here starts at rest with a restoring force odd in the
            displacement (linear, Bouc-Wen, the symmetric column section), so x(−ẍg) = −x(ẍg)
            exactly and the flipped pair is a real sample: twice the records for free.
        train_window: train on the first ``train_window`` steps of each sample only (None: all).
            Every response starts at rest and depends on the ground motion up to its time only,
            so a prefix is an exact sample. Each step then costs ``train_window / T`` of a full
            one; validation and test use the whole record.
        train_window_epochs: train on the window for this many epochs, then on whole records
            (None: every epoch): the cheap prefixes learn the strong motion, the last epochs the
            free vibration and residual drift that follow it.
        max_epochs: length of the cosine schedule.
        config: the whole training config (plain containers) it was made from, kept in its
            hyper-parameters so that a checkpoint says what it was trained on.
        signature: what the network takes and gives (`mcgru.simulate.Signature` or its
            `to_dict`): its sizes, and the names, units and ranges `mcgru predict` checks.

    The scalers and training ranges are taken from the trainer's datamodule at `setup` (and come
    back from any checkpoint).
    """

    def __init__(self, model, optim=None, *, sign_flip: bool = False, train_window: int | None = None,
                 train_window_epochs: int | None = None, max_epochs: int = 1, config: dict | None = None,
                 signature: Signature | dict | None = None):
        super().__init__()
        if signature is None:
            raise ValueError(f"this checkpoint {OLD_CHECKPOINT}")
        self.signature = signature if isinstance(signature, Signature) else Signature.from_dict(signature)
        model = dict(model) if isinstance(model, dict) else model.model_dump()
        optim = optim if isinstance(optim, OptimConfig) else section(OptimConfig, optim or {})
        if train_window is not None and (isinstance(train_window, bool) or not isinstance(train_window, int)
                                         or train_window < 1):
            raise ValueError(f"train_window must be an integer >= 1 or None, got {train_window!r}")
        self.save_hyperparameters({"model": model, "optim": optim.model_dump(), "sign_flip": bool(sign_flip),
                                   "train_window": train_window, "train_window_epochs": train_window_epochs,
                                   "max_epochs": int(max_epochs), "config": config,
                                   "signature": self.signature.to_dict()},
                                  logger=False)  # the run's params are the flattened config, logged once
        sizes = {"structure_size": len(self.signature.features), "output_size": len(self.signature.responses)}
        self.network = build_model(model["name"], **{k: v for k, v in model.items() if k != "name"}, **sizes)
        self.optim, self.sign_flip, self.max_epochs = optim, sign_flip, max_epochs
        self.train_window, self.train_window_epochs = train_window, train_window_epochs
        self.scalers = Scalers(structure_size=sizes["structure_size"], response_size=sizes["output_size"])
        # rows: the inputs, the features, the PGA (g), in the signature's order; [min, max] each
        self.register_buffer("train_ranges", torch.full((len(self._range_rows()), 2), float("nan"),
                                                        dtype=torch.float64))
        self.val_metrics = displacement_metrics("val")
        self.val_structures: dict[int, str] = {}  # structure_id -> name, of the validation split
        self.val_subset_r2: SubsetR2 | None = None  # `val/<index>/r2`, made at setup
        self.test_prefix = "test"
        self.evaluation: Evaluation | None = None
        self.calibration: Calibration | None = None  # its bands, calibrated after the fit (checkpoints.export)

    @classmethod
    def from_config(cls, config, signature: Signature) -> SurrogateModule:
        """The module of a `mcgru.config.Config`, sized by ``signature`` (its datamodule's), which
        keeps the config's `public_dict` (credentials masked: a checkpoint is a run's artifact)."""
        return cls(config.model, config.optim, sign_flip=config.data.sign_flip,
                   train_window=config.data.train_window, train_window_epochs=config.data.train_window_epochs,
                   max_epochs=config.trainer.max_epochs, config=config.public_dict(), signature=signature)

    def setup(self, stage: str) -> None:
        """Take the datamodule's scalers (and, when fitting, its training ranges)."""
        dm = getattr(self.trainer, "datamodule", None)
        if dm is None or getattr(dm, "fitted_scalers", None) is None:
            return
        if not self.signature.same_quantities(dm.signature):
            raise ValueError(f"the network takes and gives {self.signature.to_dict()} but the dataset "
                             f"{dm.dataset_path} holds {dm.signature.to_dict()}")
        self.scalers.load_state_dict(dm.fitted_scalers.state_dict())
        if stage in ("fit", "validate"):
            self.val_structures = {row["structure_id"]: row["name"] for row in dm.structure_table("val")}
            self.val_subset_r2 = SubsetR2(max(self.val_structures, default=-1) + 1)
        if stage == "fit":
            ranges = dm.train_ranges()
            rows = [ranges[kind][name] if kind != "pga" else ranges["pga"] for kind, name in self._range_rows()]
            self.train_ranges.copy_(torch.tensor(rows, dtype=torch.float64))

    def _range_rows(self) -> list[tuple[str, str]]:
        """(kind, name) of the rows of ``train_ranges``: the inputs, the features, the PGA."""
        return ([("inputs", name) for name in self.signature.input_names]
                + [("features", name) for name in self.signature.feature_names] + [("pga", "pga")])

    def ranges(self) -> dict:
        """The training data's [min, max]: {"inputs": {name: [min, max]}, "features": {name:
        [min, max]}, "pga": [min, max] (g)}, in the signature's units."""
        ranges: dict = {"inputs": {}, "features": {}}
        for (kind, name), row in zip(self._range_rows(), self.train_ranges.cpu()):
            span = [float(v) for v in row]
            if kind == "pga":
                ranges["pga"] = span
            else:
                ranges[kind][name] = span
        return ranges

    def _physical(self, response: torch.Tensor) -> torch.Tensor:
        """Normalised responses [.., R] -> physical units, flattened on this device."""
        return self.scalers.denormalize("response", response.float()).flatten()

    def forward(self, ground_motion: torch.Tensor, structure: torch.Tensor) -> torch.Tensor:
        """Normalised responses [B, T, R] from normalised inputs [B, T, 1] and [B, F]."""
        return self.network(ground_motion, structure)

    def _loss(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(MSE over the valid steps, prediction [B, T, R])."""
        prediction = self(batch["ground_motion"], batch["structure"])
        return nn.functional.mse_loss(*valid_steps(batch["mask"], prediction, batch["response"])), prediction

    def training_step(self, batch: dict, batch_idx: int) -> torch.Tensor:
        windowed = self.train_window is not None and (
            self.train_window_epochs is None or self.current_epoch < self.train_window_epochs)
        if windowed:  # [B, T, 1] -> [B, train_window, 1]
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
        self.log(VAL_LOSS, loss, on_epoch=True, sync_dist=True, prog_bar=True, batch_size=batch_size)
        mask = batch["mask"]
        prediction, target = valid_steps(mask, prediction, batch["response"])
        self.val_metrics.update(self._physical(prediction), self._physical(target))
        self.log_dict(self.val_metrics, on_epoch=True, batch_size=batch_size)
        if self.val_subset_r2 is not None:  # per validation structure: [B, T, R] ids of every value
            subset = batch["structure_id"][:, None, None].expand_as(batch["response"])
            self.val_subset_r2.update(self._physical(prediction), self._physical(target),
                                      valid_steps(mask, subset)[0].flatten())

    def on_validation_epoch_end(self) -> None:
        if self.val_subset_r2 is None:
            return
        r2 = self.val_subset_r2.compute().reshape(-1)  # [n] (torchmetrics squeezes n = 1), synchronised over ranks
        self.val_subset_r2.reset()
        # the same numbers on every rank (compute() reduced the sums): sync_dist averages equals
        self.log_dict({val_r2_key(name): float(r2[s]) for s, name in self.val_structures.items()}, sync_dist=True)

    def on_test_epoch_start(self) -> None:
        self._test_metrics = displacement_metrics(self.test_prefix, sync=False).to(self.device)
        self._test_parts: list[dict[str, np.ndarray]] = []

    def test_step(self, batch: dict, batch_idx: int) -> None:
        """Predict a batch in physical units and keep it for the `Evaluation` (on one device)."""
        prediction = self.scalers.denormalize("response", self(batch["ground_motion"], batch["structure"]).float())
        target = self.scalers.denormalize("response", batch["response"].float())  # [B, T, R]
        mask = batch["mask"]  # [B, T, 1]
        self._test_metrics.update(*(values.flatten() for values in valid_steps(mask, prediction, target)))
        values = {"prediction": prediction, "target": target.masked_fill(~mask, float("nan")),
                  "valid_steps": mask[..., 0].sum(dim=1), "ci": masked_pearson(prediction, target, mask),
                  "features": batch["structure"], "inputs": batch["inputs"],
                  **{key: batch[key] for key in ("drift_length", "truncation_drift", "status", "structure_id",
                                                 "record_id", "pga")}}
        self._test_parts.append({key: value.detach().cpu().numpy() for key, value in values.items()})

    def on_test_epoch_end(self) -> None:
        scores = {key: float(value) for key, value in self._test_metrics.compute().items()}
        self.evaluation = Evaluation.from_batches(self._test_parts, scores, self.test_prefix, self.signature)

    def predict_step(self, batch, batch_idx: int) -> torch.Tensor:
        """(ground acceleration [B, T, 1] m/s², features [B, F]) -> responses [B, T, R]."""
        ground_acceleration, structure = batch
        normalised = self(self.scalers.normalize("ground_motion", ground_acceleration),
                          self.scalers.normalize("structure", structure))
        return self.scalers.denormalize("response", normalised.float()).cpu()

    def configure_optimizers(self):
        optimizer = torch.optim.Adam(self.parameters(), lr=self.optim.lr, weight_decay=self.optim.weight_decay)
        if self.optim.scheduler == "cosine":
            cosine = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=self.max_epochs)
            return {"optimizer": optimizer, "lr_scheduler": cosine}
        if self.optim.scheduler == "plateau":
            plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(
                optimizer, factor=0.5, patience=self.optim.plateau_patience)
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
                   f"checkpoint so far is kept (lower optim.lr or set trainer.gradient_clip_val)")
        logger = trainer.logger
        if trainer.is_global_zero and isinstance(logger, BufferedLogger):
            logger.set_tag(STOP_REASON_TAG, message)
            logger.flush()  # sent, or kept in the run's outbox, before this (spawned) process ends
        raise NonFiniteLossError(message)
