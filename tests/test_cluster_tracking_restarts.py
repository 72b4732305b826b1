"""A tracking server that dies during a training, for real: `make server` (tests/servers.py) is
SIGKILLed mid-fit and started again on the same port and store. MLflow's own HTTP retries are
turned off here (``MLFLOW_HTTP_REQUEST_MAX_RETRIES=0``) so that what carries the metrics across is
mcgru's buffer (`mcgru.tracking.outbox`), not a long blocking retry. Two kills over five epochs lose
nothing; a server that stays away past ``tracking.server_wait_s`` leaves the training finished,
its checkpoint local and a message naming what is missing, which `mcgru sync` then logs."""

from __future__ import annotations

import hashlib

import lightning.pytorch as pl
import pytest
from mlflow import MlflowClient
from servers import restartable_mlflow_server

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import load_config
from mcgru.surrogate import checkpoints
from mcgru.tracking import outbox
from mcgru.training import exported_checkpoint, train

pytestmark = [pytest.mark.long, pytest.mark.usefixtures("one_thread")]  # each starts a server
EPOCHS = 5
EPOCH_KEYS = ("train/loss", "val/loss", "val/mse", "val/mae", "val/r2")
"""What the module logs once per epoch (and Lightning's ``epoch``, twice at the same step)."""


@pytest.fixture
def one_request(monkeypatch):
    """Each MLflow request tried once, answered within 10 s."""
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "10")


def _config(url, data_dir, tmp_path, experiment: str, wait_s: float):
    return load_config("linear", "mcgru", "smoke", [
        f"tracking.tracking_uri={url}", f"data.data_dir={data_dir}", f"tracking.experiment={experiment}",
        f"tracking.checkpoint_dir={tmp_path / 'checkpoints'}", f"tracking.server_wait_s={wait_s}",
        f"trainer.max_epochs={EPOCHS}", f"trainer.patience={EPOCHS}"])


class KillServer(pl.Callback):
    """At the end of the given epochs: SIGKILL the server (once the previous restart answers, so
    that a live server dies each time) and, with ``restart``, start it again without waiting;
    counts the epoch metrics the logger holds unsent at the next epoch end (`buffered`)."""

    def __init__(self, server, epochs, *, restart: bool):
        self.server, self.epochs, self.restart = server, set(epochs), restart
        self.kills, self.buffered = 0, 0

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if self.kills:
            self.buffered = max(self.buffered, len(trainer.logger.pending()[0]))
        if trainer.current_epoch in self.epochs:
            self.server.wait()
            self.server.kill()
            self.kills += 1
            if self.restart:
                self.server.start(wait=False)


def _histories(client, run_id) -> dict[str, list[int]]:
    return {key: [m.step for m in client.get_metric_history(run_id, key)] for key in EPOCH_KEYS}


def _artifacts(client, run_id, path=None) -> dict[str, int]:
    files = {}
    for info in client.list_artifacts(run_id, path):
        files.update(_artifacts(client, run_id, info.path) if info.is_dir else {info.path: info.file_size})
    return files


def test_a_training_whose_server_is_killed_twice_logs_every_epoch_its_test_and_checkpoint(
        tmp_path, data_dir, one_request):
    with restartable_mlflow_server(tmp_path / "server") as server:
        killer = KillServer(server, epochs=(1, 3), restart=True)
        metrics = train(_config(server.url, data_dir, tmp_path, "restarts", wait_s=120), extra_callbacks=[killer])
        run_id = metrics["run_id"]
        client = MlflowClient(server.url)
        run = client.get_run(run_id)
        histories = _histories(client, run_id)
        files = _artifacts(client, run_id)
    local = exported_checkpoint(tmp_path / "checkpoints" / run_id)
    [served] = (tmp_path / "server" / "artifacts").glob(f"*/{run_id}/artifacts/{tracking.CHECKPOINT_ARTIFACT}")
    found = sum(len(steps) for steps in histories.values())
    print(f"\nserver restarts survived: {server.restarts} (SIGKILL at the end of epochs 1 and 3 of {EPOCHS}); "
          f"epoch metrics expected {EPOCHS * len(EPOCH_KEYS)}, found {found} (at most {killer.buffered} "
          f"held back at once while the server was away); test metrics "
          f"{sorted(k for k in run.data.metrics if k.startswith('test/'))}; checkpoint artifact "
          f"{files.get(tracking.CHECKPOINT_ARTIFACT)} bytes")
    assert killer.kills == server.restarts == 2
    assert killer.buffered > 0  # metrics were made while the server was down, and waited
    assert run.info.status == "FINISHED"
    for key, steps in histories.items():  # one value per epoch, none twice
        assert len(steps) == len(set(steps)) == EPOCHS, (key, steps)
    assert {"test/mse", "test/mae", "test/r2", "test/n_samples"} <= set(run.data.metrics)
    assert run.data.metrics["test/r2"] == pytest.approx(metrics["test/r2"])
    assert {tracking.CHECKPOINT_ARTIFACT, tracking.SUBSETS_ARTIFACT, tracking.PREDICTIONS_ARTIFACT} <= set(files)
    assert hashlib.sha256(served.read_bytes()).digest() == hashlib.sha256(local.read_bytes()).digest()
    assert outbox.Outbox.load(local.parent) is None  # nothing left pending


def test_a_server_away_past_the_limit_leaves_a_finished_training_and_mcgru_sync_logs_the_rest(
        tmp_path, data_dir, one_request, capsys):
    root = tmp_path / "checkpoints"
    with restartable_mlflow_server(tmp_path / "server") as server:
        killer = KillServer(server, epochs=(0,), restart=False)
        metrics = train(_config(server.url, data_dir, tmp_path, "away", wait_s=2), extra_callbacks=[killer])
        message = capsys.readouterr().err
        run_id = metrics["run_id"]
        folder = root / run_id
        pending = outbox.Outbox.load(folder)
        best = checkpoints.read(exported_checkpoint(folder))  # the checkpoint is kept, whole
        server.start()
        client = MlflowClient(server.url)
        before = client.get_run(run_id)
        assert main(["sync", run_id, "--checkpoint-dir", str(root)]) == 0
        synced = capsys.readouterr()
        run = client.get_run(run_id)
        histories = _histories(client, run_id)
        files = _artifacts(client, run_id)
    print(f"\nserver away from epoch 1 of {EPOCHS} past tracking.server_wait_s=2: {len(pending.metrics)} metrics "
          f"and steps {pending.steps} kept in {outbox.OUTBOX_FILE}; the message:\n{message}\n"
          f"after `mcgru sync`: status {run.info.status}, epoch metrics expected {EPOCHS * len(EPOCH_KEYS)}, "
          f"found {sum(map(len, histories.values()))}")
    assert best["metrics"]["test/r2"] == pytest.approx(metrics["test/r2"])
    last_step = max(step for key, _, _, step in pending.metrics if key == "val/loss")
    assert f"run {run_id} is not complete in {server.url}" in message
    assert "did not answer" in message and "tracking.server_wait_s" in message
    for key in ("val/loss", "train/loss", "test/mse", "test/r2"):  # each metric key with its steps
        steps = sorted({step for k, _, _, step in pending.metrics if k == key})
        assert f"{key} at step{'s' if len(steps) > 1 else ''} {', '.join(map(str, steps))}" in message
    assert pending.steps == ["artifacts test/ (table, figures, predictions)",
                             f"artifact {tracking.CHECKPOINT_ARTIFACT}",
                             "the MLflow model (logged and registered)", "status FINISHED"]
    assert f"not done: {', '.join(pending.steps)}" in message
    assert f"mcgru sync {run_id} --checkpoint-dir {root}" in message
    assert before.info.status == "RUNNING" and "test/r2" not in before.data.metrics
    assert "everything is logged" in synced.out
    assert run.info.status == "FINISHED" and tracking.TAG_PENDING not in run.data.tags
    assert run.data.metrics["test/r2"] == pytest.approx(metrics["test/r2"])
    for key, steps in histories.items():
        assert len(steps) == len(set(steps)) == EPOCHS and last_step in steps, (key, steps)
    assert {tracking.CHECKPOINT_ARTIFACT, tracking.SUBSETS_ARTIFACT, tracking.PREDICTIONS_ARTIFACT} <= set(files)
    assert outbox.Outbox.load(folder) is None
