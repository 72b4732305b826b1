"""`train(config) -> metrics`: the one training function, used by the CLI and by the tuner.

One call = one MLflow run, in three steps: `setup` (`mcgru.training.setup`) makes the trainer,
datamodule, module and store; `fit` opens the run on global rank 0 and fits with Lightning (any
devices/strategy; EarlyStopping and ModelCheckpoint on `val/loss`); `finish`
(`mcgru.training.publish`) then tests the best checkpoint on this process only, over every test
sample exactly once, and logs the per-subset table and figures, the predictions, the exported
checkpoint and the MLflow model.
Several processes (`strategy="ddp"`, whose launcher re-runs the calling script for the other
devices; `trainer.num_nodes` > 1, one `torchrun` or SLURM task per node): global rank 0 alone
opens, logs, tests and finishes the run; the other ranks only fit and return `{}`.
A tracking server that goes away costs nothing (`mcgru.tracking.outbox`): the run's opening is
retried, the epoch metrics are buffered, and the final writes are retried for up to
``tracking.server_wait_s``; what is still not logged then stays in the run's checkpoint folder,
named in a message, until `sync` (`mcgru sync RUN_ID`) logs it.
"""

from __future__ import annotations

import functools
import uuid
from pathlib import Path

from mcgru import tracking
from mcgru.config import Config, validate
from mcgru.surrogate.module import NonFiniteLossError
from mcgru.tracking import outbox
from mcgru.training.publish import finish, mark_stopped, stop_reason, write_failed
from mcgru.training.setup import LAST_CHECKPOINT, Setup, setup
from mcgru.training.signals import Interrupted, signal_of

TAG_LAYOUT = "mcgru.layout"
"""Run tag: processes x samples each loads per step (their strategy, accelerator), `mcgru.training.processes`."""


def train(config: Config | dict, *, extra_callbacks=(), parent_run_id: str | None = None,
          run_name: str | None = None, log_checkpoint: bool = True,
          resume_run_id: str | None = None, continue_finished: bool = False) -> dict:
    """Train the config's model on its case, test it and log everything to one MLflow run.

    Args:
        config: from `load_config` (a mapping is validated first).
        extra_callbacks: more Lightning callbacks (e.g. Optuna's pruning callback).
        parent_run_id: make the run a child of this MLflow run (tuner trials, compare).
        run_name: instead of `<case>-<model>-<time>`; it then leads each epoch line.
        log_checkpoint: log the exported checkpoint `checkpoint/best.pt` and the test
            predictions as artifacts.
        resume_run_id: continue that interrupted run from its `last.ckpt`, in the same run.
        continue_finished: resume `resume_run_id` even if it is FINISHED (to train it further,
            e.g. to a larger `trainer.max_epochs`); it is then tested and logged again.

    Returns:
        `val/loss` (best), `test/mse`, `test/mae`, `test/r2`, `test/ci_mean`, `test/ci_median`,
        `test/n_samples`, `best_epoch` and `run_id`; `{}` on DDP ranks > 0.

    Raises:
        ValueError: bad config (before any data is built or run opened); `resume_run_id` is
            FINISHED and `continue_finished` is not set.
        FloatingPointError: the loss became NaN/inf before any checkpoint was written.
        Interrupted: SIGINT or SIGTERM stopped the fit (the run is marked KILLED).
    """
    made = setup(config if isinstance(config, Config) else validate(config),
                 extra_callbacks=extra_callbacks, run_name=run_name)
    run_id = fit(made, parent_run_id=parent_run_id, run_name=run_name, resume_run_id=resume_run_id,
                 continue_finished=continue_finished)
    if not made.leader:
        return {}
    return finish(made, run_id, log_checkpoint)


def fit(made: Setup, *, parent_run_id: str | None = None, run_name: str | None = None,
        resume_run_id: str | None = None, continue_finished: bool = False) -> str | None:
    """Build (or find) the dataset, open (or reopen) the run and fit; the run's id on rank 0,
    None on the other ranks (see `train` for the arguments and errors). A fit stopped by a
    non-finite loss returns too: its best checkpoint so far is tested."""
    client = made.store.client()
    retrying = functools.partial(outbox.retrying, tracking_uri=made.store.tracking_uri,
                                 wait_s=made.config.tracking.server_wait_s)
    if resume_run_id is not None and made.leader and not continue_finished:
        _refuse_finished(retrying(lambda: client.get_run(resume_run_id).info.status, what=f"for run {resume_run_id}"),
                         resume_run_id)
    run_id = _open(made, retrying, parent_run_id=parent_run_id, run_name=run_name,
                   resume_run_id=resume_run_id) if made.leader else None
    # every rank loads the checkpoint it resumes from: across nodes its folder must be shared
    resume_from = (retrying(lambda: _last_checkpoint(client, resume_run_id), what=f"for run {resume_run_id}")
                   if resume_run_id is not None else None)
    try:
        # weights_only explicit: TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD turns an unset one into full unpickling
        made.trainer.fit(made.module, datamodule=made.datamodule, ckpt_path=resume_from, weights_only=True)
    except BaseException as err:
        stopped = isinstance(err, NonFiniteLossError) or (  # spawned ranks' errors come wrapped
            made.leader and isinstance(err, Exception) and stop_reason(client, run_id, made.best.dirpath) is not None)
        if not stopped:  # a non-finite loss goes on to test the best checkpoint so far
            if made.leader:
                mark_stopped(client, run_id, "FAILED" if isinstance(err, Exception) else "KILLED")
            signum = signal_of(err)
            if signum is not None:
                raise Interrupted(run_id, signum) from err
            if isinstance(err, OSError) and not isinstance(err, ConnectionError) and made.leader:
                raise write_failed(err, run_id) from None
            raise
    _leave_process_group()
    return run_id


def _refuse_finished(status: str, run_id: str) -> None:
    if status == "FINISHED":
        raise ValueError(f"run {run_id} is FINISHED: it was tested and its results are logged; "
                         "resuming would train on from its last epoch and test and log it again. Pass "
                         "--continue-finished (continue_finished=True) to do that, e.g. with a larger "
                         "--max-epochs")


def _open(made: Setup, retrying, *, parent_run_id, run_name, resume_run_id) -> str:
    """On rank 0: build (or find) the dataset before a run exists, then open the run (retried:
    one run however often) and point the checkpoints and the trainer's logger at it; its id."""
    made.datamodule.prepare_data()
    trainer, store = made.trainer, made.store
    layout_tag = (f"{trainer.world_size} x {made.batch_per_process} samples "
                  f"({type(trainer.strategy).__name__}, {trainer.accelerator.__class__.__name__})")
    token = uuid.uuid4().hex  # the same in every attempt: one run, however often the opening is retried
    run_id = retrying(lambda: _open_run(store, made.config, layout_tag, name=run_name, parent_run_id=parent_run_id,
                                        resume_run_id=resume_run_id, token=token), what="the opening of a run")
    made.best.dirpath = made.latest.dirpath = str(store.checkpoint_dir / run_id)
    trainer.logger = outbox.BufferedLogger(store.tracking_uri, run_id, store.checkpoint_dir / run_id)
    return run_id


def _open_run(store, config: Config, layout_tag: str, *, name, parent_run_id, resume_run_id, token) -> str:
    """Open the run (`tracking.open_run`; reopen ``resume_run_id``) and tag its checkpoint folder
    and layout; its id. Safe to call again after a failure (same ``token``)."""
    client = store.client()
    if resume_run_id is not None:
        run_id = resume_run_id
        client.update_run(run_id, status="RUNNING")
    else:
        run_id = tracking.open_run(store, config, name=name, parent_run_id=parent_run_id, token=token)
    client.set_tag(run_id, tracking.TAG_CHECKPOINT_DIR, str(store.checkpoint_dir / run_id))
    client.set_tag(run_id, TAG_LAYOUT, layout_tag)
    return run_id


def _last_checkpoint(client, run_id: str) -> str:
    folder = client.get_run(run_id).data.tags.get(tracking.TAG_CHECKPOINT_DIR)
    last = Path(folder or "") / LAST_CHECKPOINT
    if not folder or not last.is_file():
        raise ValueError(f"run {run_id} has no resumable checkpoint ({last} missing); only runs "
                         "trained on this machine with their checkpoint folder kept can resume")
    return str(last)


def _leave_process_group() -> None:
    """End this process's part in the fit's process group (ddp, torchrun, SLURM; ddp_spawn's
    parent holds none): the test that follows on rank 0 alone must not wait for the other
    ranks, which have returned (a one-device Trainer's barriers use the default group)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
