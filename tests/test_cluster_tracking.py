"""A shared tracking server, for real: one `mlflow server` process per module (tests/servers.py)
on a free local port, artifacts served over HTTP. A training run and a 2-worker tuning smoke log
their metrics, per-subset table and checkpoint through it; `mcgru evaluate RUN_ID` downloads
that checkpoint back and `mcgru predict RUN_ID` leaves no download behind; a 2-node,
1-process-per-node gloo job (torchrun on localhost) gives exactly one run whose test covers
every test sample once."""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mlflow import MlflowClient
from servers import free_port, mlflow_server

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import TrackingConfig, load_config
from mcgru.training import datamodule

SPACE = """
defaults:
  objective: {metric: val/loss, direction: minimize}
  sampler: {seed: 5, n_startup_trials: 2}
  parameters:
    model.hidden_size: {type: int, low: 4, high: 12}
models:
  mcgru: {}
"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow-server")
    with mlflow_server(root) as url:
        yield url, root


pytestmark = pytest.mark.usefixtures("one_thread")


def _files(client: MlflowClient, run_id: str, path: str | None = None) -> dict[str, int]:
    """{artifact path: size in bytes} of a run, recursively, as the server lists them."""
    files = {}
    for info in client.list_artifacts(run_id, path):
        files.update(_files(client, run_id, info.path) if info.is_dir else {info.path: info.file_size})
    return files


def _served_file(root: Path, run_id: str, artifact: str) -> Path:
    [path] = (root / "artifacts").glob(f"*/{run_id}/artifacts/{artifact}")
    return path


PREDICT_AND_LIST = """
import sys
from pathlib import Path
from mcgru import tracking
from mcgru.cli import main
assert main(["predict", sys.argv[1], "--tracking-uri", sys.argv[2], "--record", "farfield/12a", "--pga", "0.5",
             "--mass", "150", "--stiffness", "40000", "--out", sys.argv[3]]) == 0
folder = Path(tracking.store._downloads().name)
print("downloads", folder, *sorted(p.name for p in folder.rglob("*") if p.is_file()))
"""


def test_a_training_run_logs_over_http_and_evaluate_downloads_its_checkpoint(
        server, data_dir, tmp_path, capsys):
    url, root = server
    overrides = [f"tracking.tracking_uri={url}", f"data.data_dir={data_dir}",
                 f"tracking.checkpoint_dir={tmp_path / 'checkpoints'}", "tracking.experiment=http-train"]
    assert main(["train", "linear", "--preset", "smoke", *(f"--set={o}" for o in overrides)]) == 0
    run_id = capsys.readouterr().out.split("run_id")[1].split()[0]
    client = MlflowClient(url)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and run.info.artifact_uri.startswith("mlflow-artifacts:")
    assert {"val/loss", "test/r2", "test/mae", "test/n_samples"} <= set(run.data.metrics)
    assert len(client.get_metric_history(run_id, "val/loss")) == 2
    files = _files(client, run_id)
    assert {"checkpoint/best.pt", "test/subsets.csv", "test/subsets.json", "test/predictions.npz",
            "config.yaml"} <= set(files)
    # the bytes went over HTTP into the server's own artifact folder
    served = _served_file(root, run_id, "checkpoint/best.pt")
    assert served.stat().st_size == files["checkpoint/best.pt"] > 0
    table = _served_file(root, run_id, "test/subsets.csv").read_text().splitlines()
    dm = datamodule(load_config("linear", "mcgru", "smoke", overrides))
    dm.setup("test")
    assert len(table) == 1 + len(dm.structure_table("test"))

    # evaluate RUN_ID: the checkpoint comes back over HTTP, the evaluation goes into the run
    assert main(["evaluate", run_id, "--set", f"tracking.tracking_uri={url}"]) == 0
    assert "farfield/r2" in capsys.readouterr().out
    downloaded = tracking.download(tracking.Store.from_config(TrackingConfig(tracking_uri=url)),
                                   run_id, tracking.CHECKPOINT_ARTIFACT)
    assert hashlib.sha256(downloaded.read_bytes()).digest() == hashlib.sha256(served.read_bytes()).digest()
    assert downloaded.is_relative_to(tracking.store._downloads().name)  # this process's folder, gone at its exit
    # predict RUN_ID in a process of its own: the checkpoint comes into that process's temporary
    # folder, which is gone when the process ends ($TMPDIR left as it was)
    temporary = tmp_path / "tmp"
    temporary.mkdir()
    done = subprocess.run([sys.executable, "-c", PREDICT_AND_LIST, run_id, url, str(tmp_path / "out.csv")],
                          env={**os.environ, "TMPDIR": str(temporary), "OMP_NUM_THREADS": "1"},
                          cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    [line] = [line for line in done.stdout.splitlines() if line.startswith("downloads ")]
    _, folder, *copied = line.split()
    assert Path(folder).parent == temporary and copied == ["best.pt"]  # it was there during the call
    assert list(temporary.iterdir()) == [] and (tmp_path / "out.csv").is_file()
    after = _files(client, run_id)
    assert "farfield/subsets.csv" in after
    assert client.get_run(run_id).data.metrics["farfield/r2"] == pytest.approx(run.data.metrics["test/r2"])
    print(f"\ntracking server round trip: run {run_id}, artifacts (bytes): "
          + ", ".join(f"{k} {after[k]}" for k in ("checkpoint/best.pt", "test/subsets.csv",
                                                   "test/subsets.json", "test/predictions.npz")))


PREDICT_AND_LIST = """
import sys
from pathlib import Path
from mcgru import tracking
from mcgru.cli import main
assert main(["predict", sys.argv[1], "--tracking-uri", sys.argv[2], "--record", "farfield/12a", "--pga", "0.5",
             "--mass", "150", "--stiffness", "40000", "--out", sys.argv[3]]) == 0
folder = Path(tracking.store._downloads().name)
print("downloads", folder, *sorted(p.name for p in folder.rglob("*") if p.is_file()))
"""


def test_a_two_worker_tuning_smoke_logs_its_trials_over_http(server, data_dir, tmp_path):
    url, root = server
    space = tmp_path / "space.yaml"
    space.write_text(SPACE)
    assert main([
        "tune", "linear", "--model", "mcgru", "--preset", "smoke", "--rungs", "2", "--workers", "2",
        "--storage", f"sqlite:///{tmp_path}/optuna.db", "--study", "http", "--search-space", str(space),
        "--tuned-dir", str(tmp_path / "tuned"), "--set", f"tracking.tracking_uri={url}",
        "--set", f"data.data_dir={data_dir}", "--set", f"tracking.checkpoint_dir={tmp_path / 'ckpt'}",
        "--set", "tracking.experiment=http-tune"]) == 0
    client = MlflowClient(url)
    experiment = client.get_experiment_by_name("http-tune")
    runs = client.search_runs([experiment.experiment_id])
    [parent] = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    assert len(children) == 2 and all(r.info.status == "FINISHED" for r in children)
    assert all("test/r2" in r.data.metrics and "optuna.value" in r.data.metrics for r in children)
    # the study's best trial, as the parent run names it: two trials may tie (the smoke preset
    # can give equal values), and then Optuna's best is the first of them, not min()'s pick
    [best] = [r for r in children if r.data.tags["optuna.trial"] == parent.data.tags["optuna.best_trial"]]
    assert best.data.metrics["optuna.value"] == min(r.data.metrics["optuna.value"] for r in children)
    assert "checkpoint/best.pt" in _files(client, best.info.run_id)  # the best keeps it
    assert "test/subsets.csv" in _files(client, best.info.run_id)
    assert "plots/optimization_history.png" in _files(client, parent.info.run_id)
    assert _served_file(root, best.info.run_id, "checkpoint/best.pt").stat().st_size > 0


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_two_nodes_one_process_each_give_one_run_testing_every_sample_once(server, tmp_path):
    """torchrun on localhost as two nodes (--node-rank 0 and 1), gloo, each node with its own
    data and checkpoint folders (no shared file system): one MLflow run, opened and tested by
    global rank 0; node 1 writes no checkpoint."""
    url, _ = server
    port = free_port()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo", "PYTHONUNBUFFERED": "1"}

    def node(rank: int) -> subprocess.Popen:
        return subprocess.Popen([
            sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node", "1",
            "--node-rank", str(rank), "--master-addr", "127.0.0.1", "--master-port", str(port),
            "-m", "mcgru", "train", "linear", "--preset", "smoke", "--strategy", "ddp",
            "--num-nodes", "2", "--devices", "1", "--accelerator", "cpu",
            "--set", f"tracking.tracking_uri={url}", "--set", "tracking.experiment=two-nodes",
            "--set", f"data.data_dir={tmp_path / f'data-{rank}'}",
            "--set", f"tracking.checkpoint_dir={tmp_path / f'checkpoints-{rank}'}",
        ], env=env, cwd=tmp_path, stdout=open(tmp_path / f"node-{rank}.log", "w"), stderr=subprocess.STDOUT)

    nodes = [node(0), node(1)]
    try:
        codes = [process.wait(timeout=400) for process in nodes]
    finally:
        for process in nodes:
            if process.poll() is None:
                process.kill()
                process.wait()
    logs = [(tmp_path / f"node-{rank}.log").read_text() for rank in (0, 1)]
    assert codes == [0, 0], logs
    client = MlflowClient(url)
    [run] = client.search_runs([client.get_experiment_by_name("two-nodes").experiment_id])
    assert run.info.status == "FINISHED"
    assert re.search(rf"^run_id +{run.info.run_id}$", logs[0], re.M) and "test/n_samples" not in logs[1]
    config = load_config("linear", "mcgru", "smoke", [f"data.data_dir={tmp_path / 'data-0'}"])
    dm = datamodule(config)
    dm.setup("test")
    assert run.data.metrics["test/n_samples"] == len(dm.dataset("test"))
    store = tracking.Store.from_config(TrackingConfig(tracking_uri=url))
    predictions = np.load(tracking.download(store, run.info.run_id, tracking.PREDICTIONS_ARTIFACT))
    assert len(predictions["prediction"]) == len(dm.dataset("test"))
    assert list((tmp_path / "checkpoints-0" / run.info.run_id).glob("best-*.ckpt"))
    assert not list((tmp_path / "checkpoints-1").rglob("*.ckpt"))
    print(f"\n2-node run: {run.info.run_id} (test/n_samples {int(run.data.metrics['test/n_samples'])})")
