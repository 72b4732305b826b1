"""A training whose own writes fail, without privileges: a full disk (RLIMIT_FSIZE, with SIGXFSZ
ignored so that a write past the limit fails with EFBIG instead of killing the process; it binds
root too, unlike a read-only folder) while a checkpoint is written, and a folder that cannot be
made while the test artifacts are logged. Each gives one line naming the path, leaves nothing
marked complete that is not (no FINISHED run, no half checkpoint), and completes once the disk
takes files again: `--resume` for the fit, `mcgru sync` for the artifacts."""

from __future__ import annotations

import contextlib
import os
import re
import resource
import signal
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from mlflow import MlflowClient
from mlflow.utils.file_utils import local_file_uri_to_path

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import load_config
from mcgru.surrogate import checkpoints
from mcgru.tracking import outbox
from mcgru.training import LAST_CHECKPOINT, exported_checkpoint, train

pytestmark = pytest.mark.usefixtures("one_thread")


def _overrides(tmp_path, data_dir) -> list[str]:
    return [f"tracking.tracking_uri=sqlite:///{tmp_path}/mlflow.db", f"data.data_dir={data_dir}"]


@contextlib.contextmanager
def _file_size_limit(limit: int):
    """Files of this process may not grow past ``limit`` bytes (the soft RLIMIT_FSIZE; SIGXFSZ
    ignored: such a write fails with EFBIG); both restored after."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, handler)


class FullDiskAtEpoch(pl.Callback):
    """The disk is full (`_file_size_limit`) from the end of validation of ``epoch``, before the
    checkpoints of that epoch are written, until the fit fails."""

    def __init__(self, epoch: int, limit: int):
        self.epoch, self.limit, self.full = epoch, limit, contextlib.ExitStack()

    def on_validation_end(self, trainer, pl_module) -> None:  # Lightning runs ModelCheckpoint's after it
        if trainer.current_epoch == self.epoch and not trainer.sanity_checking:
            self.full.enter_context(_file_size_limit(self.limit))

    def on_exception(self, trainer, pl_module, exception) -> None:
        self.full.close()


def test_a_checkpoint_write_on_a_full_disk_names_the_file_and_the_run_resumes(tmp_path, data_dir, capsys):
    config = load_config("linear", "mcgru", "smoke", _overrides(tmp_path, data_dir))
    checkpoint_size = 4096  # below any checkpoint of the smoke network (~20 kB)
    with pytest.raises(OSError) as raised:
        train(config, extra_callbacks=[FullDiskAtEpoch(1, checkpoint_size)])
    assert resource.getrlimit(resource.RLIMIT_FSIZE)[0] != checkpoint_size
    message = str(raised.value)
    client = MlflowClient(config.tracking.tracking_uri)
    [run] = client.search_runs([client.get_experiment_by_name("mcgru").experiment_id])
    run_id = run.info.run_id
    folder = tmp_path / "checkpoints" / run_id
    print(f"\nfull disk at epoch 1: {message}\nleft in {folder}: {sorted(p.name for p in folder.iterdir())}")
    assert "\n" not in message
    assert re.search(rf"cannot write {re.escape(str(folder))}/(best-epoch=1|last)\.ckpt: File too large", message)
    assert f"--resume {run_id}" in message
    assert run.info.status == "FAILED" and not client.list_artifacts(run_id, "checkpoint")
    # no half-written checkpoint: the temporary file is gone, the epoch-0 ones are whole
    assert not list(folder.glob(".*.tmp")) and not exported_checkpoint(folder).exists()
    assert checkpoints.read(folder / LAST_CHECKPOINT)["epoch"] == 0
    assert [checkpoints.read(p)["epoch"] for p in folder.glob("best-*.ckpt")] == [0]

    # space is back: the same run goes on from epoch 0's last.ckpt and finishes (epoch 1, whose
    # checkpoint failed after its validation was logged, is validated and logged again)
    assert main(["train", "linear", "--preset", "smoke", "--resume", run_id,
                 *(f"--set={o}" for o in _overrides(tmp_path, data_dir))]) == 0
    capsys.readouterr()
    run = client.get_run(run_id)
    steps = [m.step for m in client.get_metric_history(run_id, "val/loss")]
    assert run.info.status == "FINISHED" and len(set(steps)) == config.trainer.max_epochs
    assert checkpoints.read(exported_checkpoint(folder))["epoch"] == 1
    assert [a.path for a in client.list_artifacts(run_id, "checkpoint")] == [tracking.CHECKPOINT_ARTIFACT]


class BlockedArtifactFolder(pl.Callback):
    """At the end of the fit, a file takes the place of the run's artifact folder ``test/``."""

    def __init__(self, tracking_uri: str):
        self.tracking_uri, self.path = tracking_uri, None

    def on_fit_end(self, trainer, pl_module) -> None:
        run = MlflowClient(self.tracking_uri).get_run(trainer.logger.run_id)
        self.path = Path(local_file_uri_to_path(run.info.artifact_uri)) / "test"
        self.path.write_text("not a folder")


def test_an_artifact_write_that_fails_leaves_the_run_unfinished_and_mcgru_sync_completes_it(
        tmp_path, data_dir, capsys):
    config = load_config("linear", "mcgru", "smoke", _overrides(tmp_path, data_dir))
    blocker = BlockedArtifactFolder(config.tracking.tracking_uri)
    metrics = train(config, extra_callbacks=[blocker])
    message = capsys.readouterr().err
    run_id = metrics["run_id"]
    folder, client = tmp_path / "checkpoints" / run_id, MlflowClient(config.tracking.tracking_uri)
    run = client.get_run(run_id)
    print(f"\nartifact folder blocked:\n{message}")
    assert f"run {run_id} is not complete" in message and str(blocker.path) in message
    assert "not done: artifacts test/ (table, figures, predictions), artifact checkpoint/best.pt" in message
    assert f"mcgru sync {run_id} --checkpoint-dir {tmp_path / 'checkpoints'}" in message
    assert run.info.status == "FAILED" and "mcgru sync" in run.data.tags[tracking.TAG_PENDING]
    assert "test/r2" in run.data.metrics and not client.list_artifacts(run_id, "checkpoint")
    assert checkpoints.read(exported_checkpoint(folder))["metrics"]["test/r2"] == pytest.approx(metrics["test/r2"])

    blocker.path.unlink()  # the folder can be made again
    assert main(["sync", run_id, "--checkpoint-dir", str(tmp_path / "checkpoints")]) == 0
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and tracking.TAG_PENDING not in run.data.tags
    assert [m.value for m in client.get_metric_history(run_id, "test/r2")] == [pytest.approx(metrics["test/r2"])]
    assert {a.path for a in client.list_artifacts(run_id, "test")} >= {tracking.SUBSETS_ARTIFACT,
                                                                     tracking.PREDICTIONS_ARTIFACT}
    assert [a.path for a in client.list_artifacts(run_id, "checkpoint")] == [tracking.CHECKPOINT_ARTIFACT]
    assert outbox.Outbox.load(folder) is None


class MakesFolder:
    """Unpickled, it makes the folder ``path`` (what a pickled object can do: anything)."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return os.makedirs, (self.path,)


def test_resume_refuses_a_pickled_object_even_when_the_environment_asks_torch_to_unpickle(tmp_path, data_dir,
                                                                                            monkeypatch):
    config = load_config("linear", "mcgru", "smoke", _overrides(tmp_path, data_dir))
    store = tracking.Store.from_config(config)
    run_id = tracking.open_run(store, config)
    last = store.checkpoint_dir / run_id / LAST_CHECKPOINT
    last.parent.mkdir(parents=True)
    made = tmp_path / "made-by-unpickling"
    torch.save({"state_dict": {}, "hyper_parameters": {}, "epoch": 0, "global_step": 0, "loops": MakesFolder(made)},
               last)
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    with pytest.raises(Exception) as refused:
        train(config, resume_run_id=run_id)
    assert not made.exists(), "resuming unpickled the checkpoint's object"
    message = str(refused.value)
    assert isinstance(refused.value, ValueError) and str(last) in message and "\n" not in message, message
    assert MlflowClient(config.tracking.tracking_uri).get_run(run_id).info.status == "FAILED"
