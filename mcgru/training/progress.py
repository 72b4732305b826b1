"""Progress of a fit anyone can read: one line per epoch on stdout and the run's ETA in the bar.

`EpochLine` prints, on global rank 0, with or without a terminal (nohup, SLURM, CI, a pipe)::

    epoch  3/40  train/loss 0.01234 (-)  val/r2 0.851 (-)  val/mae 2.31 mm  elapsed 5m12s  eta 31m05s

`RunProgressBar` is Lightning's tqdm bar with that ETA of the whole run (``run_eta``) in its
postfix. Both time the epochs of this process only (a resumed run's earlier epochs are not
timed here) and cap the ETA at what is left of ``trainer.max_time`` (then marked ``(max_time)``).
"""

from __future__ import annotations

import sys
import time

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Timer, TQDMProgressBar
from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm

from mcgru.evaluation.metrics import TRAIN_LOSS, VAL_MAE, VAL_R2, metric

__all__ = ["EpochLine", "RunProgressBar", "callbacks", "eta_seconds", "format_duration", "plan"]

def eta_seconds(elapsed: float, epochs_done: int, epochs_total: int, time_left: float | None = None) -> float:
    """Seconds until the fit ends: the `epochs_total - epochs_done` epochs left at the mean epoch
    time so far (`elapsed` s over `epochs_done` epochs, both counted in this process), at most
    `time_left` s (what is left of max_time; none left = 0)."""
    eta = (epochs_total - epochs_done) * elapsed / epochs_done
    return eta if time_left is None else min(eta, max(time_left, 0.0))


def format_duration(seconds: float) -> str:
    """``12m05s``, or ``1h02m05s`` from an hour on (rounded to the second)."""
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s"


def _timer(trainer: pl.Trainer) -> Timer | None:
    """The Timer callback Lightning adds for `max_time`, if any."""
    return next((c for c in trainer.callbacks if isinstance(c, Timer)), None)


class RunClock:
    """Wall time since this process started training, and the run's ETA from it."""

    def start(self, trainer: pl.Trainer) -> None:
        """At `on_train_start` (a resumed fit starts at its restored epoch)."""
        self.started, self.first_epoch = time.monotonic(), trainer.current_epoch

    def elapsed(self) -> float:
        """Seconds since `start`."""
        return time.monotonic() - self.started

    def eta(self, trainer: pl.Trainer, epochs_completed: int) -> str | None:
        """``31m05s`` (``3m00s (max_time)`` when max_time ends the fit first) once the run has
        `epochs_completed` epochs, at least one of them in this process; else None."""
        done = epochs_completed - self.first_epoch
        if done < 1:
            return None
        timer = _timer(trainer)
        left = timer.time_remaining() if timer is not None else None
        seconds = eta_seconds(self.elapsed(), done, trainer.max_epochs - self.first_epoch, left)
        return format_duration(seconds) + (" (max_time)" if left is not None and seconds >= left else "")


def plan(trainer: pl.Trainer) -> str:
    """``fit: epochs 1-60 of 94 steps, 2 processes x 16 samples per step (DDPStrategy), max_time
    00:01:20:00``: what the fit is about to run (printed once, before its first epoch)."""
    loader = trainer.train_dataloader
    batch = getattr(loader, "batch_size", None) if loader is not None else None
    timer = _timer(trainer)
    limit = f", max_time {format_duration(timer.time_remaining())} left" if timer is not None else ""
    return (f"fit: epochs {trainer.current_epoch + 1}-{trainer.max_epochs} of {trainer.num_training_batches} steps, "
            f"{trainer.world_size} process{'es' if trainer.world_size > 1 else ''} x {batch} samples per step "
            f"({type(trainer.strategy).__name__}){limit}")


class EpochLine(pl.Callback):
    """Prints one flushed line per epoch to stdout on global rank 0: epoch N/max_epochs,
    `train/loss` (-), `val/r2` (-) and `val/mae` (in the responses' unit, metres as mm) of that
    epoch, each with its unit (`mcgru.evaluation.metrics.metric`), elapsed time, run ETA; led by `label`
    when given (the run's name, so the lines of trials that share a terminal can be told apart)."""

    def __init__(self, label: str | None = None):
        self.clock, self.label = RunClock(), label
        self.validated_epoch: int | None = None

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.clock.start(trainer)
        if trainer.is_global_zero:
            print(self._lead() + plan(trainer), flush=True)

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.sanity_checking:
            self.validated_epoch = trainer.current_epoch

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # Lightning 2.6 runs an epoch's validation inside its training epoch, before this hook
        if not trainer.is_global_zero:
            return
        epoch, total, metrics = trainer.current_epoch + 1, trainer.max_epochs, trainer.callback_metrics
        parts = [f"epoch {epoch:>{len(str(total))}}/{total}", metric(TRAIN_LOSS, float(metrics[TRAIN_LOSS]))]
        if self.validated_epoch == trainer.current_epoch:
            signature = pl_module.signature  # the unit of the responses
            parts += [metric(VAL_R2, float(metrics[VAL_R2]), signature, ".3f"),
                      metric(VAL_MAE, float(metrics[VAL_MAE]), signature, ".3g")]
        else:
            parts.append("val not run this epoch")
        parts += [f"elapsed {format_duration(self.clock.elapsed())}", f"eta {self.clock.eta(trainer, epoch)}"]
        Tqdm.write(self._lead() + "  ".join(parts))  # clears and redraws a bar on the terminal
        sys.stdout.flush()

    def _lead(self) -> str:
        return f"{self.label}  " if self.label else ""


class RunProgressBar(TQDMProgressBar):
    """Lightning's tqdm bar, its postfix led by the ETA of the whole run (``run_eta``), from the
    second epoch of this process on."""

    def __init__(self):
        super().__init__()
        self.clock = RunClock()

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_train_start(trainer, pl_module)
        self.clock.start(trainer)

    def get_metrics(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> dict:
        # also called by the sanity check's validation, before training (and the clock) started
        eta = None if trainer.sanity_checking else self.clock.eta(trainer, trainer.current_epoch)
        return {**({"run_eta": eta} if eta else {}), **super().get_metrics(trainer, pl_module)}


def callbacks(bar: bool, label: str | None = None) -> list[pl.Callback]:
    """`EpochLine` (its lines led by `label`), and `RunProgressBar` if `bar` (stderr is a terminal)."""
    return [EpochLine(label), *([RunProgressBar()] if bar else [])]
