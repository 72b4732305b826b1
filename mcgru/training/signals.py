"""How a training stops on SIGTERM or Ctrl-C (SIGINT): every rank of a fit at the same step,
the run marked KILLED, the command's exit code 128 + the signal's number."""

from __future__ import annotations

import signal

import lightning.pytorch as pl
from lightning.pytorch.utilities.exceptions import SIGTERMException


class Interrupted(KeyboardInterrupt):
    """A training stopped by SIGINT (Ctrl-C) or SIGTERM, after its run was marked KILLED.

    `exit_code` is 128 + the signal's number (130, 143): what the command line exits with.
    """

    def __init__(self, run_id: str | None, signum: int):
        self.run_id, self.signum, self.exit_code = run_id, signum, 128 + signum
        name = signal.Signals(signum).name
        super().__init__(f"run {run_id} stopped by {name} and marked KILLED; continue it with --resume {run_id}"
                         if run_id is not None else  # a rank > 0 of a distributed fit: rank 0 has the run
                         f"this process of a distributed fit stopped by {name}; rank 0 marks its run KILLED")


class StopOnSignal(pl.Callback):
    """SIGTERM or Ctrl-C (SIGINT) stops every rank of a fit at the same step, also when several
    ranks get it.

    Lightning's own SIGTERM handler broadcasts from rank 0 inside the signal handler; when more
    than one rank is signalled (`pkill`, a scheduler signalling every task, Lightning's own
    forwarding to its children) the broadcasts no longer pair up and the ranks hang (seen here
    with 2 gloo processes; Lightning issue 20806 describes the race). Ctrl-C raised
    KeyboardInterrupt wherever the process was, also inside an MLflow write to SQLite, whose
    interrupted transaction kept the database locked, so marking the run failed ("database is
    locked") and the command exited 1. For the training epochs this handler replaces both: it
    only notes the signal; after each training batch the ranks reduce the note (one all-reduce
    of a flag, as `StopOnNonFiniteLoss` does) and, if any rank was signalled, every rank raises
    in that step (`SIGTERMException`, or KeyboardInterrupt for Ctrl-C), which `train` turns into
    a KILLED run and exit code 143 or 130. A second Ctrl-C interrupts at once.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signalled: int | None = None  # the signal noted, None before any
        self._previous: dict[int, object] = {}

    def _note(self, signum, frame) -> None:
        if signum == signal.SIGINT and self.signalled == signal.SIGINT:
            raise KeyboardInterrupt  # Ctrl-C twice: do not wait for the step to end
        self.signalled = signum

    def on_train_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        # after Lightning has installed its handlers (it restores the original ones at teardown)
        self._previous = {signum: signal.signal(signum, self._note) for signum in self.SIGNALS}

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module, outputs, batch, batch_idx) -> None:
        if trainer.strategy.reduce_boolean_decision(self.signalled is not None, all=False):
            raise KeyboardInterrupt if self.signalled == signal.SIGINT else SIGTERMException

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous)
        self._previous = {}


def signal_of(err: BaseException) -> int | None:
    """SIGTERM or SIGINT if `err` is how Lightning ends a fit on that signal, else None."""
    if isinstance(err, SIGTERMException):  # raised by the loops after Lightning's SIGTERM handler
        return signal.SIGTERM
    if isinstance(err, KeyboardInterrupt) or (  # Lightning turns Ctrl-C into sys.exit(1)
            isinstance(err, SystemExit) and isinstance(err.__context__, KeyboardInterrupt)):
        return signal.SIGINT
    return None
