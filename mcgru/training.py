"""`train(config) -> metrics`: the one training function, used by the CLI and by the tuner.

One call = one MLflow run: fit with Lightning (any devices/strategy; EarlyStopping and
ModelCheckpoint on `val/loss`), then, on this process only, the final test over every test
sample exactly once (a one-device Trainer over the best Lightning checkpoint), the per-subset
table and figures, the predictions and the exported checkpoint.
Several processes (`strategy="ddp"`, whose launcher re-runs the calling script for the other
devices; `trainer.num_nodes` > 1, one `torchrun` or SLURM task per node): global rank 0 alone
opens, logs, tests and finishes the run; the other ranks only fit and return `{}`.
A tracking server that goes away costs nothing (`mcgru.outbox`): the run's opening is retried,
the epoch metrics are buffered, and the final writes (`FINAL_STEPS`) are retried for up to
``tracking.server_wait_s``; what is still not logged then stays in the run's checkpoint folder,
named in a message, until `sync` (`mcgru sync RUN_ID`) logs it.
"""

from __future__ import annotations

import functools
import math
import signal
import sys
import time
import uuid
import warnings
from pathlib import Path

import lightning.pytorch as pl
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.utilities.exceptions import SIGTERMException
import mlflow
from mlflow.exceptions import MlflowException

from mcgru import checkpoints, layout, masking, memory, outbox, progress, serving, terminal, tracking
from mcgru.config import Config, TrackingConfig, load_config, validate
from mcgru.data import CaseDataModule
from mcgru.evaluation import evaluate
from mcgru.lightning_module import STOP_REASON_TAG, NonFiniteLossError, StopOnNonFiniteLoss, SurrogateModule
from mcgru.metrics import VAL_LOSS

__all__ = ["train", "sync", "load_config", "datamodule", "Interrupted"]

LAST_CHECKPOINT = "last.ckpt"
TAG_LAYOUT = "mcgru.layout"
"""Run tag: processes x samples each loads per step (their strategy, accelerator), `mcgru.layout`."""
TEST_STEP, CHECKPOINT_STEP, MODEL_STEP, STATUS_STEP = (
    "artifacts test/ (table, figures, predictions)", f"artifact {tracking.CHECKPOINT_ARTIFACT}",
    "the MLflow model (logged and registered)", "status FINISHED")
FINAL_STEPS = (TEST_STEP, CHECKPOINT_STEP, MODEL_STEP, STATUS_STEP)
"""A run's writes after its test, in order (its metrics go first), as `mcgru.outbox.Outbox` names them."""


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


def _signal_of(err: BaseException) -> int | None:
    """SIGTERM or SIGINT if `err` is how Lightning ends a fit on that signal, else None."""
    if isinstance(err, SIGTERMException):  # raised by the loops after Lightning's SIGTERM handler
        return signal.SIGTERM
    if isinstance(err, KeyboardInterrupt) or (  # Lightning turns Ctrl-C into sys.exit(1)
            isinstance(err, SystemExit) and isinstance(err.__context__, KeyboardInterrupt)):
        return signal.SIGINT
    return None


def datamodule(config: Config, *, scalers=None, **fields) -> CaseDataModule:
    """The case's datamodule of ``config`` (``scalers`` of a trained module skip fitting; keyword
    ``fields`` replace fields of its `data` section, e.g. ``ground_motion_set="nearfield"``)."""
    return CaseDataModule(config.case, config.data, seed=config.seed, scalers=scalers, **fields)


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
    config = config if isinstance(config, Config) else validate(config)
    terminal.quiet()  # one Lightning banner per process, here too (tuner workers, scripts)
    memory.keep_freed_memory()  # each step reuses the last one's blocks (mcgru.memory)
    store = tracking.Store.from_config(config)
    pl.seed_everything(config.seed, workers=True, verbose=False)
    # the folders of both ModelCheckpoints are set below on global rank 0, which alone writes
    # checkpoints; Lightning broadcasts rank 0's folder to every rank when fitting starts
    checkpoint = ModelCheckpoint(filename="best-{epoch}", monitor=VAL_LOSS, mode="min", save_top_k=1)
    # every epoch, for --resume (save_last=True writes only when the best improves, Lightning 2.6)
    latest = ModelCheckpoint(filename=LAST_CHECKPOINT.removesuffix(".ckpt"), monitor=None, save_top_k=1,
                             enable_version_counter=False)
    on_terminal = sys.stderr.isatty()  # the bar on a terminal; one line per epoch on stdout always
    trainer = pl.Trainer(
        **{**config.trainer.trainer_kwargs(), **layout.trainer_layout(config.trainer, config.data.batch_size)},
        logger=False,
        plugins=[checkpoints.AtomicCheckpointIO()],
        callbacks=[checkpoint, latest, EarlyStopping(VAL_LOSS, patience=config.trainer.patience),
                   StopOnNonFiniteLoss(), StopOnSignal(), memory.KeepFreedMemory(),
                   *progress.callbacks(bar=on_terminal, label=run_name),
                   *extra_callbacks],
        default_root_dir=store.checkpoint_dir, enable_model_summary=False,
        enable_progress_bar=on_terminal)
    # data.batch_size is the effective batch: each process loads its share (mcgru.layout)
    dm = datamodule(config, batch_size=layout.batch_per_process(config.data.batch_size, trainer.world_size))
    # Lightning knows this process's global rank before fitting, however it was started (its
    # own DDP launcher, torchrun on each node, SLURM, ddp_spawn's parent): rank 0 alone opens,
    # logs and finishes the one MLflow run; the other ranks (other devices, other nodes) never
    # need its id.
    leader = trainer.global_rank == 0
    client = store.client()
    retrying = functools.partial(outbox.retrying, tracking_uri=store.tracking_uri,
                                 wait_s=config.tracking.server_wait_s)
    if resume_run_id is not None and leader and not continue_finished:
        status = retrying(lambda: client.get_run(resume_run_id).info.status, what=f"for run {resume_run_id}")
        if status == "FINISHED":
            raise ValueError(f"run {resume_run_id} is FINISHED: it was tested and its results are logged; "
                             "resuming would train on from its last epoch and test and log it again. Pass "
                             "--continue-finished (continue_finished=True) to do that, e.g. with a larger "
                             "--max-epochs")
    run_id = None
    if leader:
        dm.prepare_data()  # build (or find) the dataset before a run exists
        layout_tag = (f"{trainer.world_size} x {dm.data.batch_size} samples "
                      f"({type(trainer.strategy).__name__}, {trainer.accelerator.__class__.__name__})")
        token = uuid.uuid4().hex  # the same in every attempt: one run, however often the opening is retried
        run_id = retrying(lambda: _open(store, config, layout_tag, name=run_name, parent_run_id=parent_run_id,
                                        resume_run_id=resume_run_id, token=token), what="the opening of a run")
        checkpoint.dirpath = latest.dirpath = str(store.checkpoint_dir / run_id)
        trainer.logger = outbox.BufferedLogger(store.tracking_uri, run_id, store.checkpoint_dir / run_id)
    # every rank loads the checkpoint it resumes from: across nodes its folder must be shared
    resume_from = (retrying(lambda: _last_checkpoint(client, resume_run_id), what=f"for run {resume_run_id}")
                   if resume_run_id is not None else None)
    module = SurrogateModule.from_config(config)
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=resume_from)
    except BaseException as err:
        stopped = isinstance(err, NonFiniteLossError) or (  # spawned ranks' errors come wrapped
            leader and isinstance(err, Exception) and _stop_reason(client, run_id, checkpoint.dirpath) is not None)
        if not stopped:  # a non-finite loss goes on to test the best checkpoint so far
            if leader:
                _mark_stopped(client, run_id, "FAILED" if isinstance(err, Exception) else "KILLED")
            signum = _signal_of(err)
            if signum is not None:
                raise Interrupted(run_id, signum) from err
            if isinstance(err, OSError) and not isinstance(err, ConnectionError) and leader:
                raise _write_failed(err, run_id) from None
            raise
    _leave_process_group()
    if not leader:
        return {}
    try:
        return _finish(config, store, run_id, checkpoint, log_checkpoint, trainer.logger)
    except OSError as err:  # a local file (best.pt, a figure); the run's writes say what failed themselves
        if isinstance(err, ConnectionError):
            raise
        _mark_stopped(client, run_id, "FAILED")
        raise _write_failed(err, run_id) from None


def _write_failed(err: OSError, run_id: str) -> OSError:
    """A failed file write (named by `checkpoints.save`) in one line, with the run's state and
    how to go on."""
    what = f"{err.strerror}: {err.filename}" if err.filename and err.strerror else (err.strerror or str(err))
    return OSError(f"{what}; run {run_id} is marked FAILED: once the folder takes files again, continue "
                   f"it with --resume {run_id}")


def _open(store, config: Config, layout_tag: str, *, name, parent_run_id, resume_run_id, token) -> str:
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


def _stop_reason(client, run_id: str, folder) -> str | None:
    """The run's `STOP_REASON_TAG`: from its outbox if the server has not taken it, else the server's."""
    pending = outbox.Outbox.load(folder)
    if pending is not None and STOP_REASON_TAG in pending.tags:
        return pending.tags[STOP_REASON_TAG]
    try:
        return client.get_run(run_id).data.tags.get(STOP_REASON_TAG)
    except MlflowException:  # the server away: the tag was sent (it would be in the outbox otherwise)
        return None


def _mark_stopped(client, run_id: str, status: str) -> None:
    """Mark a stopped run (one attempt, with MLflow's own retries: the error goes on regardless)."""
    try:
        client.set_terminated(run_id, status)
    except (MlflowException, OSError) as err:
        print(f"run {run_id} could not be marked {status}: {outbox.first_line(err)}", file=sys.stderr)


def _leave_process_group() -> None:
    """End this process's part in the fit's process group (ddp, torchrun, SLURM; ddp_spawn's
    parent holds none): the test that follows on rank 0 alone must not wait for the other
    ranks, which have returned (a one-device Trainer's barriers use the default group)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def exported_checkpoint(folder: str | Path) -> Path:
    """The run's exported checkpoint in its local checkpoint folder (tag
    `tracking.TAG_CHECKPOINT_DIR`), named as its artifact `tracking.CHECKPOINT_ARTIFACT`: best.pt."""
    return Path(folder) / Path(tracking.CHECKPOINT_ARTIFACT).name


def _last_checkpoint(client, run_id: str) -> str:
    folder = client.get_run(run_id).data.tags.get(tracking.TAG_CHECKPOINT_DIR)
    last = Path(folder or "") / LAST_CHECKPOINT
    if not folder or not last.is_file():
        raise ValueError(f"run {run_id} has no resumable checkpoint ({last} missing); only runs "
                         "trained on this machine with their checkpoint folder kept can resume")
    return str(last)


def _best_checkpoint(checkpoint: ModelCheckpoint) -> Path | None:
    if checkpoint.best_model_path and Path(checkpoint.best_model_path).is_file():
        return Path(checkpoint.best_model_path)
    found = sorted(Path(checkpoint.dirpath).glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def _finish(config: Config, store, run_id, checkpoint: ModelCheckpoint, log_checkpoint: bool,
            logger: outbox.BufferedLogger) -> dict:
    """Test the best checkpoint on this one process and log the results to the run (`_publish`),
    after what the fit's ``logger`` did not send (its outbox; its memory, where that file could
    not be written)."""
    client = store.client()
    stop_reason = _stop_reason(client, run_id, checkpoint.dirpath)
    best = _best_checkpoint(checkpoint)
    if best is None:
        _mark_stopped(client, run_id, "FAILED")
        raise FloatingPointError(stop_reason or f"run {run_id} wrote no best checkpoint")
    if stop_reason:
        warnings.warn(stop_reason, RuntimeWarning, stacklevel=3)
    module = checkpoints.load(best)
    test_dm = datamodule(config, scalers=module.scalers)
    evaluation = evaluate(module, test_dm, accelerator=config.trainer.accelerator)
    content = checkpoints.read(best)
    best_score = float(content["callbacks"][checkpoint.state_key]["best_model_score"])  # min val/loss (inf: none finite)
    metrics = {VAL_LOSS: best_score if math.isfinite(best_score) else math.nan, **evaluation.metrics,
               "best_epoch": float(content["epoch"])}
    folder = Path(checkpoint.dirpath)
    if log_checkpoint:
        checkpoints.export(best, exported_checkpoint(folder), metrics)
    pending = outbox.Outbox.load(folder) or outbox.Outbox(run_id, store.tracking_uri)
    if not (pending.metrics or pending.tags):
        pending.metrics, pending.tags = logger.pending()  # ddp_spawn: this copy never sent any: none
    timestamp = int(time.time() * 1000)
    pending.metrics += [outbox.metric_entry(key, value, 0, timestamp) for key, value in evaluation.metrics.items()]
    pending.steps = [step for step in FINAL_STEPS if log_checkpoint or step not in (CHECKPOINT_STEP, MODEL_STEP)]
    pending.predictions = log_checkpoint
    _publish(store, pending, folder, config.tracking.server_wait_s, _Results(module, test_dm, evaluation))
    return {**metrics, "run_id": run_id}


class _Results:
    """What the final steps log, made when a step needs it: the best checkpoint's module, its
    test datamodule (set up) and its evaluation (`sync` makes them again from the checkpoint)."""

    def __init__(self, module=None, dm=None, evaluation=None, *, folder: Path | None = None):
        self._module, self._dm, self._evaluation, self.folder = module, dm, evaluation, folder

    @functools.cached_property
    def module(self):
        return self._module if self._module is not None else checkpoints.load(_checkpoint_in(self.folder))

    @functools.cached_property
    def config(self) -> Config:
        return validate(self.module.hparams.config)

    @functools.cached_property
    def dm(self):
        if self._dm is not None:
            return self._dm
        dm = datamodule(self.config, scalers=self.module.scalers)
        dm.prepare_data()
        dm.setup("test")
        return dm

    @functools.cached_property
    def evaluation(self):
        if self._evaluation is not None:
            return self._evaluation
        return evaluate(self.module, self.dm, accelerator=self.config.trainer.accelerator)


def _checkpoint_in(folder: Path) -> Path:
    """The exported ``best.pt`` of a run's checkpoint folder, else its best Lightning checkpoint."""
    exported = exported_checkpoint(folder)
    found = [exported] if exported.is_file() else sorted(folder.glob("best-*.ckpt"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise ValueError(f"{folder} holds no checkpoint (best.pt or best-*.ckpt) of the run")
    return found[-1]


def _publish(store, pending: outbox.Outbox, folder: Path, wait_s: float, results: _Results) -> bool:
    """Log ``pending`` to its run: its metrics and tags, then its `FINAL_STEPS` in order, each
    retried for up to ``wait_s`` s while the tracking server does not answer
    (`outbox.retrying`). Whatever fails then (or at once, a local store or a local file)
    stays in ``folder``'s outbox; the run is marked FAILED with tag `tracking.TAG_PENDING` where
    the store still answers, and a message says what is not logged and how to log it. Whether
    everything is logged."""
    client, run_id = store.client(), pending.run_id
    exported = exported_checkpoint(folder)
    actions = {
        TEST_STEP: lambda: (tracking.delete_artifacts(client, run_id, "test"),  # a continued run's are replaced
                            tracking.log_evaluation_artifacts(
                                client, run_id, results.evaluation, results.dm.structure_table("test"),
                                predictions=pending.predictions, records=results.dm.record_table("test"))),
        CHECKPOINT_STEP: lambda: client.log_artifact(run_id, str(exported),
                                                     Path(tracking.CHECKPOINT_ARTIFACT).parent.as_posix()),
        MODEL_STEP: lambda: serving.log_model(client, run_id, exported, results.dm),  # pyfunc model, registered
        STATUS_STEP: lambda: (client.delete_tag(run_id, tracking.TAG_PENDING)
                              if tracking.TAG_PENDING in client.get_run(run_id).data.tags else None,
                              client.set_terminated(run_id, "FINISHED")),
    }
    retrying = functools.partial(outbox.retrying, tracking_uri=store.tracking_uri, wait_s=wait_s)
    try:
        for start in range(0, len(pending.metrics), outbox.MAX_BATCH):
            chunk = pending.metrics[start:start + outbox.MAX_BATCH]
            retrying(lambda: client.log_batch(run_id, metrics=outbox.mlflow_metrics(chunk)), what="the run's metrics")
        if pending.tags:
            tags = [mlflow.entities.RunTag(k, v) for k, v in pending.tags.items()]
            retrying(lambda: client.log_batch(run_id, tags=tags), what="the run's tags")
        pending.metrics, pending.tags = [], {}
        while pending.steps:
            retrying(actions[pending.steps[0]], what=pending.steps[0])
            pending.steps.pop(0)
    except (OSError, MlflowException) as err:
        command = outbox.sync_command(run_id, folder.parent)
        try:
            pending.save(folder)
        except OSError as kept:
            command = f"(nothing could be kept: {kept}) --resume {run_id} once there is space"
        message = pending.report(folder, outbox.first_line(err), command)
        if not isinstance(err, outbox.StoreUnavailable):  # the store answers: say so in the run itself
            try:
                client.set_tag(run_id, tracking.TAG_PENDING, message[:5000])
                client.set_terminated(run_id, "FAILED")
            except (OSError, MlflowException):
                pass
        print(message, file=sys.stderr)
        return False
    pending.save(folder)  # nothing pending: the file goes
    return True


def sync(run_id: str, checkpoint_root: str | Path | None = None, *, tracking_uri: str | None = None,
         wait_s: float | None = None) -> bool:
    """Log what run ``run_id`` could not (its outbox, `mcgru.outbox`), from its checkpoint folder
    ``<checkpoint_root>/<run_id>`` (default: the store's, `tracking.Store`); the test artifacts
    and the model are made again from the run's best checkpoint, as at the end of its training.

    Args:
        tracking_uri: the store, if it moved (default: the one the outbox names).
        wait_s: how long to retry a server that does not answer (default: the run's
            ``tracking.server_wait_s``).

    Returns:
        Whether everything is logged now (else the message says what is not, as `train` does).

    Raises:
        ValueError: no such folder, or nothing to log there, or the outbox's store has masked
            credentials and ``tracking_uri`` is not given.
    """
    root = Path(checkpoint_root) if checkpoint_root is not None else tracking.Store.from_config(
        TrackingConfig(**({"tracking_uri": tracking_uri} if tracking_uri else {}))).checkpoint_dir
    folder = root / run_id
    pending = outbox.Outbox.load(folder)
    if pending is None:
        where = "no such folder" if not folder.is_dir() else f"no {outbox.OUTBOX_FILE} in it"
        raise ValueError(f"run {run_id}: nothing to log from {folder} ({where}; --checkpoint-dir names "
                         "the folder of the training's checkpoints)")
    if tracking_uri is None and masking.MASK in pending.tracking_uri:
        raise ValueError(f"run {run_id}: its outbox names the store with its credentials masked "
                         f"({pending.tracking_uri}); give it again: --tracking-uri URI")
    pending.tracking_uri = tracking_uri or pending.tracking_uri
    results = _Results(folder=folder)
    wait_s = results.config.tracking.server_wait_s if wait_s is None else wait_s
    store = tracking.Store.from_config(TrackingConfig(tracking_uri=pending.tracking_uri, checkpoint_dir=str(root)))
    return _publish(store, pending, folder, wait_s, results)
