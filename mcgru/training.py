"""`train(config) -> metrics`: the one training function, used by the CLI and by the tuner.

One call = one MLflow run: fit with Lightning (any devices/strategy; EarlyStopping and
ModelCheckpoint on `val/loss`), then, on this process only, the final test over every test
sample exactly once, the per-subset table and figures, and the portable checkpoint.
Under `strategy="ddp"` Lightning re-launches the calling script for ranks > 0: those processes
find the run id in `MCGRU_RUN_ID` (so there is exactly one run) and return `{}` after fitting.
"""

from __future__ import annotations

import copy
import math
import os
import signal
import sys
import warnings
from pathlib import Path

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import MLFlowLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException

from mcgru import tracking
from mcgru.config import load_config, network_kwargs, validate
from mcgru.data import CaseDataModule
from mcgru.evaluation import evaluate, pick_device, save_checkpoint
from mcgru.lightning_module import (STOP_REASON_TAG, VAL_LOSS, NonFiniteLossError,
                                    StopOnNonFiniteLoss, SurrogateModule)
from mcgru.models import build_model

__all__ = ["train", "load_config", "datamodule", "train_ranges", "Interrupted"]

RUN_ID_ENV = "MCGRU_RUN_ID"
LAST_CHECKPOINT = "last.ckpt"


class Interrupted(KeyboardInterrupt):
    """A training stopped by SIGINT (Ctrl-C) or SIGTERM, after its run was marked KILLED.

    `exit_code` is 128 + the signal's number (130, 143): what the command line exits with.
    """

    def __init__(self, run_id: str, signum: int):
        self.run_id, self.signum, self.exit_code = run_id, signum, 128 + signum
        super().__init__(f"run {run_id} stopped by {signal.Signals(signum).name} and marked KILLED; "
                         f"continue it with --resume {run_id}")


def _signal_of(err: BaseException) -> int | None:
    """SIGTERM or SIGINT if `err` is how Lightning ends a fit on that signal, else None."""
    if isinstance(err, SIGTERMException):  # raised by the loops after Lightning's SIGTERM handler
        return signal.SIGTERM
    if isinstance(err, KeyboardInterrupt) or (  # Lightning turns Ctrl-C into sys.exit(1)
            isinstance(err, SystemExit) and isinstance(err.__context__, KeyboardInterrupt)):
        return signal.SIGINT
    return None


def datamodule(config: dict, *, scalers: dict | None = None, ground_motion_set: str | None = None,
               fixed_structure: str | None = "config") -> CaseDataModule:
    """The case's datamodule as `config` describes it (`scalers` from a checkpoint skip fitting;
    `ground_motion_set` / `fixed_structure` replace the config's test set / structure)."""
    data = config["data"]
    return CaseDataModule(
        config["case"], data["preset"], batch_size=data["batch_size"],
        num_workers=data["num_workers"], data_dir=data["data_dir"],
        ground_motion_set=ground_motion_set or data["ground_motion_set"],
        fixed_structure=data["fixed_structure"] if fixed_structure == "config" else fixed_structure,
        scalers=scalers, structure_scaling=data["structure_scaling"], seed=config["seed"])


def train_ranges(dm: CaseDataModule) -> dict[str, list[float]]:
    """[min, max] of mass (kg), stiffness (N/m) and PGA (g) of `dm`'s training split."""
    structures = dm.structure_table("train")
    pgas = [pga for record in dm.record_table("train") for pga in record["pga_g"]]
    return {key: [min(s[key] for s in structures), max(s[key] for s in structures)]
            for key in ("mass", "stiffness")} | {"pga": [min(pgas), max(pgas)]}


def train(config: dict, *, extra_callbacks=(), parent_run_id: str | None = None,
          run_name: str | None = None, log_checkpoint: bool = True,
          resume_run_id: str | None = None, continue_finished: bool = False) -> dict:
    """Train the config's model on its case, test it and log everything to one MLflow run.

    Args:
        config: from `load_config` (validated again here).
        extra_callbacks: more Lightning callbacks (e.g. Optuna's pruning callback).
        parent_run_id: make the run a child of this MLflow run (tuner trials, compare).
        run_name: instead of `<case>-<model>-<time>`.
        log_checkpoint: log the portable checkpoint `checkpoint/best.pt` as an artifact.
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
    config = validate(copy.deepcopy(config))
    store = tracking.Store.from_config(config)
    relaunched = int(os.environ.get("LOCAL_RANK", "0")) > 0 and RUN_ID_ENV in os.environ
    pl.seed_everything(config["seed"], workers=True, verbose=False)
    dm = datamodule(config)
    client = store.client()
    if resume_run_id is not None and not relaunched and not continue_finished:
        status = client.get_run(resume_run_id).info.status
        if status == "FINISHED":
            raise ValueError(f"run {resume_run_id} is FINISHED: it was tested and its results are logged; "
                             "resuming would train on from its last epoch and test and log it again. Pass "
                             "--continue-finished (continue_finished=True) to do that, e.g. with a larger "
                             "--max-epochs")
    if relaunched:
        run_id = os.environ[RUN_ID_ENV]
    else:
        dm.prepare_data()  # build (or find) the dataset before a run exists
        if resume_run_id is not None:
            run_id = resume_run_id
            client.update_run(run_id, status="RUNNING")
        else:
            run_id = tracking.open_run(store, config, name=run_name, parent_run_id=parent_run_id)
        os.environ[RUN_ID_ENV] = run_id
    checkpoint_dir = store.checkpoint_dir / run_id
    resume_from = _last_checkpoint(client, run_id) if resume_run_id is not None else None
    if not relaunched:
        client.set_tag(run_id, tracking.TAG_CHECKPOINT_DIR, str(checkpoint_dir))

    trainer_config = config["trainer"]
    checkpoint = ModelCheckpoint(dirpath=checkpoint_dir, filename="best-{epoch}", monitor=VAL_LOSS,
                                 mode="min", save_top_k=1)
    # every epoch, for --resume (save_last=True writes only when the best improves, Lightning 2.6)
    latest = ModelCheckpoint(dirpath=checkpoint_dir, filename=LAST_CHECKPOINT.removesuffix(".ckpt"),
                             monitor=None, save_top_k=1, enable_version_counter=False)
    module = SurrogateModule(
        build_model(config["model"]["name"], **network_kwargs(config)),
        lr=config["optim"]["lr"], weight_decay=config["optim"]["weight_decay"],
        scheduler=config["optim"]["scheduler"], max_epochs=trainer_config["max_epochs"],
        plateau_patience=max(1, trainer_config["patience"] // 3),
        sign_flip=config["data"]["sign_flip"], train_window=config["data"]["train_window"])
    trainer = pl.Trainer(
        max_epochs=trainer_config["max_epochs"], accelerator=trainer_config["accelerator"],
        devices=trainer_config["devices"], strategy=trainer_config["strategy"],
        precision=trainer_config["precision"], log_every_n_steps=trainer_config["log_every_n_steps"],
        check_val_every_n_epoch=trainer_config["check_val_every_n_epoch"], max_time=trainer_config["max_time"],
        gradient_clip_val=config["optim"]["gradient_clip_val"],
        logger=MLFlowLogger(experiment_name=config["tracking"]["experiment"],
                            tracking_uri=store.tracking_uri, run_id=run_id),
        callbacks=[checkpoint, latest, EarlyStopping(VAL_LOSS, patience=trainer_config["patience"]),
                   StopOnNonFiniteLoss(), *extra_callbacks],
        default_root_dir=checkpoint_dir, enable_model_summary=False,
        enable_progress_bar=sys.stderr.isatty())
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=resume_from)
    except BaseException as err:
        stopped = isinstance(err, NonFiniteLossError) or (  # spawned ranks' errors come wrapped
            isinstance(err, Exception) and STOP_REASON_TAG in client.get_run(run_id).data.tags)
        if not stopped:  # a non-finite loss goes on to test the best checkpoint so far
            if not relaunched:
                client.set_terminated(run_id, "FAILED" if isinstance(err, Exception) else "KILLED")
            signum = _signal_of(err)
            if signum is not None:
                raise Interrupted(run_id, signum) from err
            raise
    if relaunched or trainer.global_rank != 0:
        return {}
    return _finish(config, store, run_id, checkpoint, log_checkpoint)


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


def _finish(config, store, run_id, checkpoint: ModelCheckpoint, log_checkpoint: bool) -> dict:
    """Test the best checkpoint on this one process and log the results to the run."""
    client = store.client()
    stop_reason = client.get_run(run_id).data.tags.get(STOP_REASON_TAG)
    best = _best_checkpoint(checkpoint)
    if best is None:
        client.set_terminated(run_id, "FAILED")
        raise FloatingPointError(stop_reason or f"run {run_id} wrote no best checkpoint")
    if stop_reason:
        warnings.warn(stop_reason, RuntimeWarning, stacklevel=3)
    state = torch.load(best, map_location="cpu", weights_only=True)
    network = build_model(config["model"]["name"], **network_kwargs(config))
    network.load_state_dict({k.removeprefix("network."): v for k, v in state["state_dict"].items()})
    scalers = state["scalers"]
    test_dm = datamodule(config, scalers=scalers)
    test_dm.setup("test")
    evaluation = evaluate(network, test_dm.test_dataloader(), scalers,
                          device=pick_device(config["trainer"]["accelerator"]))
    tracking.delete_artifacts(client, run_id, "test")  # a continued run's results are replaced
    tracking.log_evaluation(client, run_id, evaluation, test_dm.structure_table("test"))
    history = client.get_metric_history(run_id, VAL_LOSS)
    metrics = {VAL_LOSS: min((m.value for m in history if math.isfinite(m.value)), default=math.nan),
               **evaluation.metrics,
               "best_epoch": float(state["epoch"])}
    if log_checkpoint:
        path = save_checkpoint(
            Path(checkpoint.dirpath) / "best.pt", network, config=config, scalers=scalers,
            train_ranges=train_ranges(test_dm), metrics=metrics,
            model_name=config["model"]["name"], model_kwargs=network_kwargs(config))
        client.log_artifact(run_id, str(path), Path(tracking.CHECKPOINT_ARTIFACT).parent.as_posix())
    client.set_terminated(run_id, "FINISHED")
    os.environ.pop(RUN_ID_ENV, None)
    return {**metrics, "run_id": run_id}
