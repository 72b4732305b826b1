"""Training, tracking and use: every model trains on the smoke preset and leaves one MLflow run
with its metrics and artifacts; its Lightning checkpoint alone rebuilds the model, which predicts
the run's logged test predictions; bad configs are refused before any work; a 2-process DDP run
gives one run whose test covers every test sample once; resume, NaN stop, evaluate and predict
(compare: tests/test_comparison.py)."""

from __future__ import annotations

import json
import math
from unittest import mock

import lightning.pytorch as pl
import numpy as np
import pandas as pd
import pytest
import torch
from mlflow.tracking import MlflowClient

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import load_config
from mcgru.data import cases
from mcgru.data.groundmotions import load_set, prepare_record, write_at2
from mcgru.evaluation import evaluate, predict
from mcgru.evaluation import metrics as keys
from mcgru.models import MODELS
from mcgru.surrogate import checkpoints
from mcgru.surrogate.module import STOP_REASON_TAG, SurrogateModule
from mcgru.training import TAG_LAYOUT, datamodule, processes, train

ARTIFACTS = {"config.yaml", "checkpoint/best.pt", "test/subsets.csv", "test/subsets.json",
             "test/mae_ranking.png", "test/time_histories.png", "test/ci_histogram.png",
             "test/predictions.npz"}


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("data")


def store_overrides(root, data_dir) -> list[str]:
    return [f"tracking.tracking_uri=sqlite:///{root}/mlflow.db", f"data.data_dir={data_dir}"]


@pytest.fixture(scope="module")
def store_root(tmp_path_factory):
    return tmp_path_factory.mktemp("mlruns")


def smoke_config(store_root, data_dir, model="mcgru", case="linear", extra=()):
    return load_config(case, model, "smoke", [*store_overrides(store_root, data_dir), *extra])


def artifact_files(client: MlflowClient, run_id: str, path: str | None = None) -> set[str]:
    files = set()
    for info in client.list_artifacts(run_id, path):
        files |= artifact_files(client, run_id, info.path) if info.is_dir else {info.path}
    return files


@pytest.fixture(scope="module")
def mcgru_run(store_root, data_dir):
    config = smoke_config(store_root, data_dir)
    return config, train(config)


@pytest.mark.parametrize("model", [m for m in MODELS if m != "mcgru"] + ["mcgru"])
def test_every_model_trains_and_leaves_a_complete_run(model, store_root, data_dir, mcgru_run):
    config, metrics = mcgru_run if model == "mcgru" else (
        smoke_config(store_root, data_dir, model), None)
    metrics = metrics or train(config)
    client = MlflowClient(config.tracking.tracking_uri)
    run = client.get_run(metrics["run_id"])
    assert run.info.status == "FINISHED"
    assert run.info.run_name.startswith(f"linear-{model}-")
    assert {k: run.data.tags[k] for k in ("case", "model", "preset")} == {
        "case": "linear", "model": model, "preset": "smoke"}
    assert len(run.data.tags["git_commit"]) == 40
    assert run.data.tags["mcgru.run_type"] == "train"
    assert f"**{model}** trained on case **linear**" in run.data.tags["mlflow.note.content"]
    assert run.data.params["model.name"] == model
    assert run.data.params["optim.lr"] == str(config.optim.lr)
    for key in (keys.TEST_MSE, keys.TEST_MAE, keys.TEST_R2, keys.TEST_CI_MEAN):
        assert math.isclose(run.data.metrics[key], metrics[key], rel_tol=1e-6)
    assert metrics[keys.TEST_MAE] <= metrics[keys.TEST_MSE] ** 0.5 + 1e-12  # MAE <= RMSE
    epochs = [m.step for m in client.get_metric_history(run.info.run_id, keys.VAL_LOSS)]
    assert len(epochs) == config.trainer.max_epochs  # one value per epoch
    assert len(client.get_metric_history(run.info.run_id, keys.TRAIN_LOSS)) == len(epochs)
    # val R² per validation structure, every epoch; pooled over the structures it is val/r2
    dm = datamodule(config)
    dm.setup("fit")
    names = [row["name"] for row in dm.structure_table("val")]
    assert names
    for name in names:
        history = client.get_metric_history(run.info.run_id, keys.val_r2_key(name))
        assert [m.step for m in history] == epochs and all(math.isfinite(m.value) for m in history), name
    assert ARTIFACTS <= artifact_files(client, run.info.run_id)


def test_lightning_checkpoint_alone_rebuilds_the_model_and_its_logged_predictions(mcgru_run):
    """`SurrogateModule.load_from_checkpoint(best.ckpt)` predicts the run's logged test
    predictions (to 1e-6 m) and its metrics; `best.pt` is the same checkpoint, weights only."""
    config, metrics = mcgru_run
    store = tracking.Store.from_config(config)
    best = next((store.checkpoint_dir / metrics["run_id"]).glob("best-*.ckpt"))
    module = SurrogateModule.load_from_checkpoint(best, map_location="cpu")
    assert module.hparams.model == config.model.model_dump() and module.hparams.config == config.to_dict()
    assert bool(torch.isfinite(module.train_ranges).all()) and module.scalers.response_scale > 0
    # what the network takes and gives travels with it: names, units, the training ranges
    assert module.hparams.signature == cases.signature("linear").to_dict() == module.signature.to_dict()
    assert module.network.head.out_features == 1 and module.scalers.structure_min.shape == (2,)
    assert module.ranges() == {"inputs": {"mass": [120.0, 240.0], "stiffness": [30e3, 65e3]},
                               "features": {"mass": [120.0, 240.0], "stiffness": [30e3, 65e3]},
                               "pga": [0.2, 1.0]}
    dm = datamodule(config, scalers=module.scalers)
    again = evaluate(module, dm, accelerator="cpu")
    logged = np.load(tracking.download(store, metrics["run_id"], tracking.PREDICTIONS_ARTIFACT))
    np.testing.assert_allclose(again.prediction, logged["prediction"], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(again.structure_id, logged["structure_id"])
    run = MlflowClient(config.tracking.tracking_uri).get_run(metrics["run_id"]).data.metrics
    for key in (keys.TEST_MSE, keys.TEST_MAE, keys.TEST_R2, keys.TEST_CI_MEAN):
        assert again.metrics[key] == pytest.approx(run[key], rel=1e-5, abs=1e-12)
    exported = torch.load(tracking.download(store, metrics["run_id"], tracking.CHECKPOINT_ARTIFACT),
                          weights_only=True)
    assert "optimizer_states" not in exported and exported["metrics"]["test/r2"] == metrics["test/r2"]
    assert all(torch.equal(exported["state_dict"][k], v) for k, v in module.state_dict().items())

    # the per-subset table: each test structure once, metrics recomputed independently in numpy
    table = pd.read_csv(tracking.download(store, metrics["run_id"], "test/subsets.csv"))
    assert sorted(table["structure_id"]) == sorted(s["structure_id"]
                                                    for s in dm.structure_table("test"))
    assert list(table["rank_mae"]) == list(range(1, len(table) + 1))
    assert table["mae"].is_monotonic_increasing
    for row in table.itertuples():
        mask = again.structure_id == row.structure_id
        error = again.prediction[mask] - again.target[mask]
        assert row.mae == pytest.approx(np.abs(error).mean(), rel=1e-5)
        assert row.mse == pytest.approx((error ** 2).mean(), rel=1e-5)
        target = again.target[mask]
        r2 = 1 - (error ** 2).sum() / ((target - target.mean()) ** 2).sum()
        assert row.r2 == pytest.approx(r2, rel=1e-4, abs=1e-6)
    # CI is the Pearson correlation of each sample
    assert again.ci[0] == pytest.approx(np.corrcoef(again.prediction[0, :, 0], again.target[0, :, 0])[0, 1],
                                        rel=1e-6)


@pytest.mark.parametrize("override, message", [
    ("optim.lrr=1", "valid keys under optim: lr, plateau_patience, scheduler, weight_decay"),
    ("optim.lr=-1", "optim.lr = -1: Input should be greater than 0"),
    ("data.batch_size=two", "data.batch_size = 'two': Input should be a valid integer"),
    ("model.hidden_size=0", "hidden_size"),
    ("model.width=3", "valid keys under model: dropout, hidden_size, name, num_layers"),
    ("trainer.strategy=dpp", "valid: auto, ddp, ddp_spawn"),
    ("data.fixed_structure=nope", "valid: baseline"),
    ("data.sign_flip=maybe", "data.sign_flip = 'maybe': Input should be a valid boolean"),
    ("data.train_window=0", "data.train_window = 0: Input should be greater than or equal to 1"),
    ("trainer.check_val_every_n_epoch=0", "trainer.check_val_every_n_epoch = 0: Input should be greater"),
    ("trainer.max_time=5min", "trainer.max_time = '5min': must be null or a duration DD:HH:MM:SS"),
    ("trainer.precision=17", "valid" if False else "Input should be '32-true', '16-mixed'"),
])
def test_bad_configs_are_refused_before_any_work(override, message, tmp_path, capsys):
    root, data = tmp_path / "store", tmp_path / "data"
    code = main(["train", "linear", "--preset", "smoke", "--set", override,
                 *[a for o in store_overrides(root, data) for a in ("--set", o)]])
    assert code == 2
    assert message in capsys.readouterr().err
    assert not data.exists() and not (root / "mlflow.db").exists()  # no data, no run


def test_overrides_merge_over_the_preset_with_yaml_values(tmp_path):
    mine = tmp_path / "mine.yaml"
    mine.write_text("optim:\n  weight_decay: 1.0e-5\ntrainer:\n  max_epochs: 5\n")
    config = load_config("bouc_wen", "lstm", "smoke", [
        "optim.lr=3e-4", "trainer.devices=[0, 1]", "data.fixed_structure=baseline",
        "trainer.gradient_clip_val=null", "trainer.max_epochs=7"], config_files=[mine])
    assert config.optim.lr == 3e-4  # YAML 1.1 alone would read "3e-4" as a string
    assert config.trainer.devices == [0, 1]
    assert config.data.fixed_structure == "baseline"
    assert config.trainer.gradient_clip_val is None  # configs/train/bouc_wen.yaml sets 1.0
    assert config.optim.scheduler == "plateau"  # the case layer
    assert config.optim.weight_decay == 1e-5  # the user's file, over the preset
    assert config.model.hidden_size == 8 and config.trainer.max_epochs == 7  # smoke, then --set
    assert config.trainer.trainer_kwargs()["gradient_clip_val"] is None
    assert "patience" not in config.trainer.trainer_kwargs()  # EarlyStopping's, not the Trainer's


def test_a_case_can_set_its_own_preset_values_over_the_generic_preset(tmp_path):
    mine = tmp_path / "mine.yaml"
    mine.write_text("trainer:\n  max_epochs: 5\n")
    quick = load_config("column", "mcgru", "quick")
    assert quick.trainer.max_epochs == 75 and quick.trainer.patience == 40  # column's quick
    assert quick.trainer.check_val_every_n_epoch == 1  # the generic quick preset
    assert load_config("column", "mcgru", "paper").trainer.max_epochs == 120  # the case layer
    # one fixed structure (the GRU/LSTM baselines): the preset's fixed_structure settings, under --set
    fixed = load_config("column", "gru", "paper", ["data.fixed_structure=baseline"])
    assert (fixed.trainer.max_epochs, fixed.trainer.patience) == (1000, 300)
    assert load_config("column", "gru", "paper").trainer.max_epochs == 120  # not fixed: not applied
    mine_fixed = tmp_path / "fixed.yaml"
    mine_fixed.write_text("data:\n  fixed_structure: baseline\n")
    assert load_config("column", "gru", "paper", config_files=[mine_fixed]).trainer.max_epochs == 1000
    assert load_config("column", "gru", "paper", ["data.fixed_structure=baseline", "trainer.max_epochs=9"],
                       config_files=[mine]).trainer.max_epochs == 9
    assert load_config("column", "gru", "paper", ["data.fixed_structure=baseline"],
                       config_files=[mine]).trainer.max_epochs == 5  # the user's file, over it
    assert load_config("column", "gru", "quick", ["data.fixed_structure=baseline"]).trainer.max_epochs == 800
    assert load_config("linear", "mcgru", "quick").trainer.max_epochs == 40  # no section: generic
    assert load_config("column", "mcgru", "quick", config_files=[mine]).trainer.max_epochs == 5


def test_print_config_shows_the_merged_config_and_runs_nothing(tmp_path, capsys):
    import yaml

    root, data = tmp_path / "store", tmp_path / "data"
    assert main(["train", "column", "--preset", "quick", "--max-epochs", "9", "--print-config",
                 *[a for o in store_overrides(root, data) for a in ("--set", o)]]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["case"] == "column" and printed["trainer"]["max_epochs"] == 9
    assert printed == load_config("column", "mcgru", "quick", [
        *store_overrides(root, data), "trainer.max_epochs=9"]).to_dict()
    assert not data.exists() and not root.exists()


def test_unknown_case_and_model_list_the_valid_choices():
    with pytest.raises(ValueError, match="valid: linear, bouc_wen, column, frame"):
        load_config("tower", "mcgru")
    with pytest.raises(ValueError, match="valid: mcgru, gru, lstm, gru_static, lstm_static"):
        load_config("linear", "transformer")


def test_a_cpu_run_spreads_over_the_cores_and_tests_every_sample_once(tmp_path, data_dir, monkeypatch):
    """devices auto on a CPU of 2 cores (whatever this machine has): 2 ddp_spawn processes
    loading half of the effective batch each; one run, tested once over every test sample."""
    monkeypatch.setattr(processes, "usable_cores", lambda: 2)
    config = load_config("linear", "mcgru", "smoke", [
        *store_overrides(tmp_path, data_dir), "trainer.devices=auto", "data.batch_size=32"])
    metrics = train(config)
    client = MlflowClient(config.tracking.tracking_uri)
    runs = client.search_runs([tracking.Store.from_config(config).experiment_id("mcgru")])
    assert [r.info.run_id for r in runs] == [metrics["run_id"]]
    assert runs[0].info.status == "FINISHED"
    assert runs[0].data.tags[TAG_LAYOUT] == "2 x 16 samples (DDPStrategy, CPUAccelerator)"
    assert keys.VAL_LOSS in runs[0].data.metrics and keys.TEST_R2 in runs[0].data.metrics
    dm = datamodule(config)
    dm.setup("test")
    assert metrics[keys.TEST_SAMPLES] == len(dm.dataset("test"))  # no DistributedSampler padding
    logged = np.load(tracking.download(tracking.Store.from_config(config), metrics["run_id"],
                                       tracking.PREDICTIONS_ARTIFACT))
    assert len(logged["prediction"]) == len(dm.dataset("test"))
    table = pd.read_csv(tracking.download(tracking.Store.from_config(config), metrics["run_id"],
                                          "test/subsets.csv"))
    assert sorted(table["structure_id"]) == sorted(s["structure_id"]
                                                    for s in dm.structure_table("test"))
    assert table["n_samples"].sum() == len(dm.dataset("test"))


def test_resume_continues_the_same_run_from_its_last_checkpoint(tmp_path, data_dir, capsys):
    """A FINISHED run is resumed (to more epochs) only when asked: plain --resume refuses, with
    nothing trained or logged; --continue-finished trains on and replaces the test results."""
    overrides = store_overrides(tmp_path, data_dir)
    first = train(load_config("linear", "gru", "smoke", [*overrides, "trainer.max_epochs=2"]))
    last = tmp_path / "checkpoints" / first["run_id"] / "last.ckpt"
    assert torch.load(last, weights_only=True)["epoch"] == 1  # the last epoch, best or not
    resume = ["train", "linear", "--model", "gru", "--preset", "smoke", "--resume",
              first["run_id"], "--max-epochs", "3", *[a for o in overrides for a in ("--set", o)]]
    client = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    store = tracking.Store.from_config(load_config("linear", "gru", "smoke", overrides))
    assert main(resume) == 2
    assert f"run {first['run_id']} is FINISHED" in capsys.readouterr().err
    assert len(client.get_metric_history(first["run_id"], keys.TEST_MSE)) == 1
    assert len(client.get_metric_history(first["run_id"], keys.VAL_LOSS)) == 2
    code = main([*resume, "--continue-finished"])
    assert code == 0
    assert len(client.search_runs([store.experiment_id("mcgru")])) == 1
    epochs = {m.value for m in client.get_metric_history(first["run_id"], "epoch")}
    assert epochs == {0, 1, 2}  # epochs 0-1 from the first call, 2 after resuming
    assert len(client.get_metric_history(first["run_id"], keys.VAL_LOSS)) == 3  # none twice
    assert client.get_run(first["run_id"]).info.status == "FINISHED"
    subsets = json.loads(tracking.download(store, first["run_id"], "test/subsets.json").read_text())
    assert len(subsets["data"]) == 2  # replaced, not appended to (2 test structures)


def test_validating_every_other_epoch_steps_plateau_after_each_validation(tmp_path, data_dir):
    """check_val_every_n_epoch=2 with the plateau schedule and a train window trains to the end,
    validating (and so stepping the schedule) at epochs 1 and 3 only."""
    config = load_config("linear", "gru", "smoke", [
        *store_overrides(tmp_path, data_dir), "trainer.max_epochs=4", "trainer.patience=4",
        "trainer.check_val_every_n_epoch=2", "optim.scheduler=plateau", "data.train_window=20"])
    metrics = train(config)
    client = MlflowClient(config.tracking.tracking_uri)
    val_steps = {m.step for m in client.get_metric_history(metrics["run_id"], keys.VAL_LOSS)}
    epoch_at = {m.step: m.value for m in client.get_metric_history(metrics["run_id"], "epoch")}
    assert sorted(epoch_at[step] for step in val_steps) == [1, 3]
    assert len(client.get_metric_history(metrics["run_id"], keys.TRAIN_LOSS)) == 4
    assert metrics["best_epoch"] in (1, 3)
    assert client.get_run(metrics["run_id"]).data.params["data.train_window"] == "20"


class _BlowUpAtEpoch(pl.Callback):
    """Sets Adam's learning rate to 1e30 from `epoch` on, so the loss overflows to inf/NaN."""

    def __init__(self, epoch: int):
        self.epoch = epoch

    def on_train_epoch_start(self, trainer, pl_module):
        if trainer.current_epoch >= self.epoch:
            for group in trainer.optimizers[0].param_groups:
                group["lr"] = 1e30


def test_non_finite_loss_stops_with_a_message_and_keeps_the_best_checkpoint(tmp_path, data_dir):
    config = load_config("linear", "mcgru", "smoke", [
        *store_overrides(tmp_path, data_dir), "trainer.max_epochs=4", "trainer.patience=4"])
    with pytest.warns(RuntimeWarning, match="train/loss became non-finite"):
        metrics = train(config, extra_callbacks=[_BlowUpAtEpoch(1)])
    assert metrics["best_epoch"] == 0 and np.isfinite(metrics[keys.TEST_MSE])
    run = MlflowClient(config.tracking.tracking_uri).get_run(metrics["run_id"])
    assert "non-finite" in run.data.tags[STOP_REASON_TAG]
    with pytest.raises(FloatingPointError, match="train/loss became non-finite"):
        train(config, extra_callbacks=[_BlowUpAtEpoch(0)])


def test_evaluate_on_near_field_logs_into_the_run(mcgru_run, capsys):
    """Logged once under nearfield_pulse/; the same evaluation again logs nothing; one of another
    checkpoint or dataset replaces it (artifacts deleted first: MLflow appends to tables)."""
    config, metrics = mcgru_run
    command = ["evaluate", metrics["run_id"], "--ground-motions", "nearfield_pulse",
               "--tracking-uri", config.tracking.tracking_uri]
    assert main(command) == 0
    assert "nearfield_pulse/mae" in capsys.readouterr().out
    client = MlflowClient(config.tracking.tracking_uri)
    assert "nearfield_pulse/r2" in client.get_run(metrics["run_id"]).data.metrics
    assert "nearfield_pulse/subsets.csv" in artifact_files(client, metrics["run_id"])
    store = tracking.Store.from_config(config)

    def logged():
        rows = json.loads(tracking.download(store, metrics["run_id"], "nearfield_pulse/subsets.json")
                          .read_text())["data"]
        return len(client.get_metric_history(metrics["run_id"], "nearfield_pulse/mae")), len(rows)

    assert logged() == (1, 2)  # 2 test structures
    assert main(command) == 0
    printed = capsys.readouterr()
    assert "nearfield_pulse/mae" in printed.out and "not logged again" in printed.err
    assert logged() == (1, 2)
    client.set_tag(metrics["run_id"], "mcgru.evaluation.nearfield_pulse", "another checkpoint")
    assert main(command) == 0
    assert "replacing the earlier evaluation" in capsys.readouterr().err
    assert logged() == (2, 2)  # the metrics' history holds both evaluations, the table the new one


def test_predict_round_trips_an_at2_record_and_refuses_extrapolation(mcgru_run, tmp_path, capsys):
    config, metrics = mcgru_run
    path = tracking.download(tracking.Store.from_config(config), metrics["run_id"],
                             tracking.CHECKPOINT_ARTIFACT)
    module = checkpoints.load_module(path)
    dm = datamodule(config, scalers=module.scalers)
    dm.setup("test")
    structure = dm.structure_table("train")[0]
    rng = np.random.default_rng(0)
    raw = np.convolve(rng.standard_normal(3000), np.ones(5) / 5, "same")  # m/s² at dt 0.01 s
    record = write_at2(tmp_path / "mine.AT2", raw, 0.01, title="synthetic")
    args = ["predict", str(path), "--record", str(record), "--pga", "0.5",
            "--mass", str(structure["mass"]), "--stiffness", str(structure["stiffness"])]

    assert main([*args, "--out", str(tmp_path / "out.csv")]) == 0
    out = np.loadtxt(tmp_path / "out.csv", delimiter=",", skiprows=1)
    expected_ground = prepare_record(raw, 0.01) * 0.5
    np.testing.assert_allclose(out[:, 1], expected_ground, rtol=1e-5, atol=1e-6 * abs(raw).max())
    np.testing.assert_allclose(out[:, 0], np.arange(len(out)) * 0.02, atol=1e-9)
    direct = predict(module, expected_ground[None], np.array([[structure["mass"], structure["stiffness"]]]),
                     accelerator="cpu")[0]  # [T, 1]
    np.testing.assert_allclose(out[:, 2], direct[:, 0], rtol=1e-4, atol=1e-7)

    # the same path reproduces the evaluation of a test sample (dataset normalisation)
    sample = dm.dataset("test")[0]
    ground = dm.fitted_scalers.denormalize("ground_motion", sample["ground_motion"][:, 0]).numpy()
    test_structure = dm.fitted_scalers.denormalize("structure", sample["structure"]).numpy()
    evaluated = evaluate(module, dm, accelerator="cpu")
    np.testing.assert_allclose(predict(module, ground[None], test_structure[None], accelerator="cpu")[0],
                               evaluated.prediction[0], rtol=1e-4, atol=1e-7)

    capsys.readouterr()
    far = ["--mass", str(structure["mass"] * 100), "--out", str(tmp_path / "far.csv")]
    assert main([*args, *far]) == 2
    assert "outside the training range" in capsys.readouterr().err
    assert not (tmp_path / "far.csv").exists()
    assert main([*args, *far, "--allow-extrapolation"]) == 0
    assert "warning: extrapolating" in capsys.readouterr().err
    assert (tmp_path / "far.csv").exists()


def test_predict_takes_record_ids_like_simulate(mcgru_run, tmp_path):
    config, metrics = mcgru_run
    path = tracking.download(tracking.Store.from_config(config), metrics["run_id"],
                             tracking.CHECKPOINT_ARTIFACT)
    module = checkpoints.load_module(path)
    assert main(["predict", str(path), "--record", "farfield/12a", "--pga", "0.6", "--mass", "150",
                 "--stiffness", "40000", "--out", str(tmp_path / "out.csv")]) == 0
    out = np.loadtxt(tmp_path / "out.csv", delimiter=",", skiprows=1)
    farfield = load_set("farfield")
    ground = farfield.acceleration[farfield.ids.index("farfield/12a")] * 0.6
    np.testing.assert_allclose(out[:, 1], ground, rtol=1e-6)
    np.testing.assert_allclose(out[:, 2], predict(module, ground[None], np.array([[150.0, 40000.0]]),
                                                  accelerator="cpu")[0, :, 0], rtol=1e-4, atol=1e-7)


def test_a_checkpoint_of_an_older_mcgru_is_refused_naming_what_to_do(mcgru_run, tmp_path, capsys):
    config, metrics = mcgru_run
    content = torch.load(tracking.download(tracking.Store.from_config(config), metrics["run_id"],
                                           tracking.CHECKPOINT_ARTIFACT), weights_only=True)
    del content["hyper_parameters"]["signature"]  # as mcgru wrote them before the signature
    old = tmp_path / "old.pt"
    torch.save(content, old)
    assert main(["predict", str(old), "--record", "farfield/12a", "--pga", "0.5", "--mass", "150",
                 "--stiffness", "40000", "--out", str(tmp_path / "out.csv")]) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {old} was written by an older mcgru" in err and "train the model again" in err
    with pytest.raises(ValueError, match="train the model again"):
        SurrogateModule.load_from_checkpoint(old, weights_only=True)


@pytest.fixture(scope="module")
def column_run(store_root, data_dir):
    """The column's smoke training (its dataset: 4 OpenSees analyses)."""
    config = smoke_config(store_root, data_dir, case="column")
    return config, train(config)


def test_predict_takes_the_column_by_its_height_and_axial_ratio(column_run, tmp_path, capsys):
    """--height and --axial-ratio give the prediction of the mass and stiffness they imply (the
    features derived as the dataset did), both checked against the training ranges."""
    from mcgru.simulate import column

    config, metrics = column_run
    path = tracking.download(tracking.Store.from_config(config), metrics["run_id"], tracking.CHECKPOINT_ARTIFACT)
    module = checkpoints.load_module(path)
    assert module.ranges()["inputs"] == {"height": [0.8, 0.8], "axial_ratio": [0.3, 0.3]}  # smoke: train/7
    mass, stiffness = column.features(0.8, 0.3, **{k: v for k, v in cases.simulator_options("column").items()
                                                   if k in column.MODEL_OPTIONS})[0]
    common = ["predict", str(path), "--record", "farfield/12a", "--pga", "0.2"]
    assert main([*common, "--height", "0.8", "--axial-ratio", "0.3", "--out", str(tmp_path / "inputs.csv")]) == 0
    by_inputs = capsys.readouterr().out
    assert main([*common, "--mass", repr(float(mass)), "--input", f"stiffness={float(stiffness)!r}",
                 "--out", str(tmp_path / "features.csv")]) == 0
    by_features = capsys.readouterr().out
    inputs, features = (np.loadtxt(tmp_path / f, delimiter=",", skiprows=1) for f in ("inputs.csv", "features.csv"))
    np.testing.assert_array_equal(inputs, features)
    ground = load_set("farfield").acceleration[load_set("farfield").ids.index("farfield/12a")] * 0.2
    np.testing.assert_allclose(inputs[:, 2], predict(module, ground[None], np.array([[mass, stiffness]]),
                                                     accelerator="cpu")[0, :, 0], rtol=1e-5, atol=1e-8)
    peak = np.abs(inputs[:, 2]).max()
    assert f"displacement: peak |x| {peak:.4g} m" in by_inputs and f"peak {100 * peak / 0.8:.3g} %" in by_inputs
    assert "drift: give the inputs (--height, --axial-ratio)" in by_features

    for argv, message in ((["--height", "1.6", "--axial-ratio", "0.3"], "height = 1.6 m outside the training range"),
                          (["--height", "0.8"],
                           "by its inputs --height, --axial-ratio or by its features --mass, --stiffness"),
                          (["--height", "0.8", "--axial-ratio", "0.3", "--input", "span=2"],
                           "got --height, --axial-ratio, --span"),
                          (["--height", "0.8", "--axial-ratio", "1.3"], "axial_ratio = 1.3: must lie in (0, 1)")):
        assert main([*common, *argv, "--out", str(tmp_path / "refused.csv")]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "refused.csv").exists()


@pytest.mark.parametrize("kind, message", [
    ("garbage", "is binary data, not a torch file"),
    ("text", "is a text file"),
    ("empty", "is an empty file"),
    ("tensor", "holds a Tensor, not an mcgru checkpoint"),
    ("other_dict", "is a torch file but not an mcgru checkpoint (no state_dict, hyper_parameters"),
    ("directory", "is a directory"),
    ("missing", "no such checkpoint file, and no run '{path}' in sqlite:///"),
])
def test_predict_answers_a_bad_checkpoint_in_one_line_naming_it(kind, message, mcgru_run, tmp_path,
                                                                  capsys):
    config, metrics = mcgru_run
    path = tmp_path / "model.pt"
    if kind == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(4000))
    elif kind == "text":
        path.write_text("epoch,loss\n0,1.5\n")
    elif kind == "empty":
        path.touch()
    elif kind == "tensor":
        torch.save(torch.zeros(3), path)
    elif kind == "other_dict":
        torch.save({"weights": torch.zeros(3)}, path)
    elif kind == "directory":
        path.mkdir()
    code = main(["predict", str(path), "--record", "farfield/12a", "--pga", "0.5", "--mass", "150",
                 "--stiffness", "40000", "--out", str(tmp_path / "out.csv"),
                 "--tracking-uri", config.tracking.tracking_uri])
    err = capsys.readouterr().err
    assert code == 2 and not (tmp_path / "out.csv").exists()
    assert len(err.strip().splitlines()) == 1 and str(path) in err and message.format(path=path) in err, err


TINY = {"name": "gru", "hidden_size": 2, "num_layers": 1}
LINEAR = cases.signature("linear")


def module_with(network, **options) -> SurrogateModule:
    """A SurrogateModule whose network is replaced by ``network`` (to see what it is fed)."""
    module = SurrogateModule(TINY, signature=LINEAR, **options)
    module.network = network
    module.log = lambda *args, **kwargs: None
    return module


def test_the_last_lightning_checkpoint_predicts_too(mcgru_run, tmp_path, capsys):
    """Every checkpoint of a run rebuilds its model: `predict` takes `last.ckpt` as well."""
    config, metrics = mcgru_run
    last = tracking.Store.from_config(config).checkpoint_dir / metrics["run_id"] / "last.ckpt"
    assert main(["predict", str(last), "--record", "farfield/12a", "--pga", "0.5", "--mass", "150",
                 "--stiffness", "40000", "--out", str(tmp_path / "out.csv")]) == 0
    assert np.isfinite(np.loadtxt(tmp_path / "out.csv", delimiter=",", skiprows=1)).all()


def test_schedulers_are_the_configured_torch_ones():
    cosine = SurrogateModule(TINY, {"scheduler": "cosine"}, max_epochs=7, signature=LINEAR).configure_optimizers()
    assert isinstance(cosine["optimizer"], torch.optim.Adam)
    assert cosine["lr_scheduler"].T_max == 7
    plateau = SurrogateModule(TINY, {"scheduler": "plateau", "plateau_patience": 3},
                              signature=LINEAR).configure_optimizers()
    assert plateau["lr_scheduler"]["monitor"] == keys.VAL_LOSS
    assert plateau["lr_scheduler"]["scheduler"].patience == 3
    with pytest.raises(ValueError, match="'none', 'cosine' or 'plateau'"):
        SurrogateModule(TINY, {"scheduler": "step"}, signature=LINEAR)


def test_sign_flip_trains_on_negated_pairs_for_half_the_batch():
    """sign_flip feeds (−ẍg, −x) pairs: each sample keeps its pair, about half are negated."""
    seen = []

    class Recorder(torch.nn.Module):
        def forward(self, ground_motion, structure):
            seen.append(ground_motion.detach().clone())
            return ground_motion * 0

    module = module_with(Recorder(), sign_flip=True)
    torch.manual_seed(0)
    ground_motion = torch.rand(256, 5, 1) + 0.5  # positive, so a flip shows as a sign
    batch = {"ground_motion": ground_motion, "structure": torch.zeros(256, 2),
             "response": 2 * ground_motion, "mask": torch.ones(256, 5, 1, dtype=torch.bool)}
    loss = module.training_step(batch, 0)
    sign = torch.sign(seen[0][:, 0, 0])
    assert set(sign.tolist()) == {-1.0, 1.0} and 0.35 < (sign < 0).float().mean() < 0.65
    assert torch.equal(seen[0], ground_motion * sign[:, None, None])
    # the response was flipped with its own ground motion: loss of a zero prediction = mean(x²)
    assert loss.item() == pytest.approx((2 * ground_motion).square().mean().item(), rel=1e-6)
    assert torch.equal(batch["ground_motion"], ground_motion)  # the loader's batch is untouched



def test_loss_counts_the_valid_steps_only_also_with_windows_and_flips():
    """The training loss is the MSE over the mask's True steps, by hand; a window cuts the mask
    with the sequence and a sign flip leaves it as it is."""
    class Zero(torch.nn.Module):
        def forward(self, ground_motion, structure):
            return ground_motion * 0

    torch.manual_seed(0)
    response = torch.randn(6, 8, 1)
    valid = torch.tensor([8, 5, 1, 3, 8, 2])
    mask = (torch.arange(8)[None, :] < valid[:, None])[..., None]  # [6, 8, 1]
    batch = {"ground_motion": torch.randn(6, 8, 1), "structure": torch.zeros(6, 2),
             "response": response.masked_fill(~mask, 0.0), "mask": mask}
    for options, window in (({}, 8), ({"train_window": 4}, 4), ({"sign_flip": True}, 8)):
        module = module_with(Zero(), **options)
        by_hand = np.mean([response[i, t, 0].item() ** 2 for i in range(6)
                           for t in range(min(window, int(valid[i])))])
        assert module.training_step(batch, 0).item() == pytest.approx(by_hand, rel=1e-6)


def test_train_window_trains_on_the_first_steps_only():
    """train_window feeds the first N steps of ground motion and response; the rest is unseen."""
    seen = []

    class Recorder(torch.nn.Module):
        def forward(self, ground_motion, structure):
            seen.append(ground_motion.shape)
            return ground_motion * 0

    module = module_with(Recorder(), train_window=3)
    response = torch.zeros(4, 10, 1)
    response[:, 3:] = 5.0  # only beyond the window: a zero prediction costs nothing inside it
    batch = {"ground_motion": torch.ones(4, 10, 1), "structure": torch.zeros(4, 2), "response": response,
             "mask": torch.ones(4, 10, 1, dtype=torch.bool)}
    assert module.training_step(batch, 0).item() == 0.0
    assert seen == [torch.Size([4, 3, 1])]
    assert batch["response"].shape == (4, 10, 1)  # the loader's batch is untouched
    # with train_window_epochs the window ends after that many epochs: whole records follow
    module = module_with(Recorder(), train_window=3, train_window_epochs=2)
    for epoch, steps in ((0, 3), (1, 3), (2, 10), (5, 10)):
        seen.clear()
        with mock.patch.object(SurrogateModule, "current_epoch", new_callable=mock.PropertyMock,
                               return_value=epoch):
            module.training_step(batch, 0)
        assert seen == [torch.Size([4, steps, 1])], epoch
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="train_window must be an integer >= 1"):
            SurrogateModule(TINY, train_window=bad, signature=LINEAR)
