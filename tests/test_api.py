"""The Python API: `import mcgru` without torch; `mcgru.train` returns its run's id and metrics;
`mcgru.load` (run id or checkpoint) predicts what the run's test logged and what `mcgru predict`
writes, with the CLI's range check; records at another step are resampled; `predict_many`
checks every pair first; the README's and docs/api.md's examples run as they stand."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

import mcgru
from mcgru import tracking
from mcgru.cli import main
from mcgru.data.groundmotions import load_set, resample
from mcgru.prediction import ExtrapolationWarning
from mcgru.units import G

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """The keyword overrides of a store and a data folder of this module's own."""
    root = tmp_path_factory.mktemp("api")
    return {"tracking": {"tracking_uri": f"sqlite:///{root}/mlflow.db"}, "data": {"data_dir": str(root / "data")}}


@pytest.fixture(scope="module")
def trained(store):
    return mcgru.train("linear", preset="smoke", **store)


@pytest.fixture(scope="module")
def predictor(trained, store):
    return mcgru.load(trained.run_id, tracking_uri=store["tracking"]["tracking_uri"])


def record(name: str = "farfield/12a", pga: float = 0.4) -> np.ndarray:
    """A prepared far-field record [1500] (m/s², dt 0.02 s) at ``pga`` (g)."""
    farfield = load_set("farfield")
    return pga * farfield.acceleration[farfield.ids.index(name)]


def test_import_mcgru_does_not_import_torch():
    code = ("import sys, mcgru; assert 'torch' not in sys.modules, 'torch imported'; "
            "assert {'load', 'train', 'Predictor'} <= set(dir(mcgru)); print(mcgru.Predictor.__name__)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "Predictor"
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        mcgru.nope  # noqa: B018


def test_train_returns_the_runs_id_and_its_test_metrics(trained, store):
    run = MlflowClient(store["tracking"]["tracking_uri"]).get_run(trained.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["case"] == "linear"
    assert run.data.params["data.preset"] == "smoke"
    for key in ("test/mse", "test/mae", "test/r2", "test/ci_mean", "test/coverage_90", "test/peak_coverage_90",
                "test/width_90"):
        assert trained.metrics[key] == pytest.approx(run.data.metrics[key], rel=1e-6)
    assert 0 <= run.data.metrics["test/coverage_90"] <= 1 and run.data.metrics["test/width_90"] > 0
    run_id, metrics = trained  # a named tuple
    assert run_id == trained.run_id and "run_id" not in metrics


def test_overrides_are_dotted_or_by_section_and_checked_before_anything_runs(tmp_path):
    from mcgru.api import overrides_of
    from mcgru.config import load_config

    texts = overrides_of({"trainer.max_epochs": 3, "optim": {"lr": 3e-4}, "trainer": {"max_time": "00:00:05:00"}})
    config = load_config("linear", "mcgru", "smoke", texts)
    assert (config.trainer.max_epochs, config.optim.lr, config.trainer.max_time) == (3, 3e-4, "00:00:05:00")
    uri = f"sqlite:///{tmp_path}/runs/mlflow.db"
    with pytest.raises(ValueError, match="max_epochz"):
        mcgru.train("linear", preset="smoke", tracking={"tracking_uri": uri}, **{"trainer.max_epochz": 2})
    assert not (tmp_path / "runs").exists()


def store_of(store) -> tracking.Store:
    from mcgru.config import TrackingConfig

    return tracking.Store.from_config(TrackingConfig(**store["tracking"]))


def test_load_predicts_what_the_runs_test_logged(trained, store, predictor):
    """A test sample through `Predictor.predict` gives the run's logged test prediction
    (`test/predictions.npz`, written by the Trainer's test_step)."""
    from mcgru.training import datamodule

    config = tracking.run_config(store_of(store), trained.run_id)
    dm = datamodule(config, scalers=predictor.module.scalers)
    dm.setup("test")
    sample = dm.dataset("test")[0]
    ground = dm.fitted_scalers.denormalize("ground_motion", sample["ground_motion"][:, 0]).numpy()
    mass, stiffness = dm.fitted_scalers.denormalize("structure", sample["structure"]).numpy()
    logged = np.load(tracking.download(store_of(store), trained.run_id, tracking.PREDICTIONS_ARTIFACT))
    with warnings.catch_warnings():  # a test structure may lie outside the training ranges
        warnings.simplefilter("ignore", ExtrapolationWarning)
        predicted = predictor.predict(ground, 0.02, mass=float(mass), stiffness=float(stiffness),
                                      allow_extrapolation=True)
    np.testing.assert_allclose(predicted, logged["prediction"][0], rtol=1e-4, atol=1e-7)


def test_load_by_run_id_or_checkpoint_predicts_as_mcgru_predict(trained, store, predictor, tmp_path, capsys):
    uri = store["tracking"]["tracking_uri"]
    out = tmp_path / "cli.csv"
    assert main(["predict", trained.run_id, "--tracking-uri", uri, "--record", "farfield/12a", "--pga", "0.4",
                 "--mass", "200", "--stiffness", "60000", "--out", str(out)]) == 0
    cli = np.loadtxt(out, delimiter=",", skiprows=1)  # time_s, ground_acceleration_m_s2, displacement_m
    np.testing.assert_allclose(cli[:, 1], record(), rtol=1e-12)
    by_run = predictor.predict(cli[:, 1], 0.02, mass=200, stiffness=60e3)
    assert by_run.shape == (1500, 1)
    np.testing.assert_allclose(by_run[:, 0], cli[:, 2], rtol=1e-6, atol=1e-9)
    checkpoint = store_of(store).checkpoint_dir / trained.run_id / "best.pt"
    by_file = mcgru.load(checkpoint).predict(cli[:, 1], 0.02, mass=200, stiffness=60e3)
    np.testing.assert_array_equal(by_file, by_run)
    assert predictor.signature.response_names == ("displacement",)
    assert set(predictor.ranges) == {"inputs", "features", "pga"} and predictor.dt == 0.02
    with pytest.raises(ValueError, match=f"no run '0123456789abcdef' in {re.escape(uri)}"):
        mcgru.load("0123456789abcdef", tracking_uri=uri)


def test_predict_band_returns_a_band_around_the_point_prediction_as_mcgru_predict_writes_it(predictor, tmp_path):
    responses, band = predictor.predict_band([record()], 0.02, [{"mass": 200, "stiffness": 60e3}])
    np.testing.assert_array_equal(responses[0], predictor.predict(record(), 0.02, mass=200, stiffness=60e3))
    assert band.level == 0.9 and band.lower.shape == band.upper.shape == responses.shape
    assert np.all(band.lower < responses) and np.all(responses < band.upper)
    peak = np.abs(responses).max(axis=1)
    assert np.all(band.peak_lower <= peak) and np.all(peak <= band.peak_upper)
    _, wider = predictor.predict_band([record()], 0.02, [{"mass": 200, "stiffness": 60e3}], level=0.99)
    assert np.all(wider.upper - wider.lower >= band.upper - band.lower)
    with pytest.raises(ValueError, match=r"level = 1.0 is not valid: a band's nominal level lies in \(0, 1\)"):
        predictor.predict_band([record()], 0.02, [{"mass": 200, "stiffness": 60e3}], level=1.0)
    out = tmp_path / "cli.csv"
    with pytest.raises(SystemExit):
        main(["predict", str(predictor.source), "--record", "farfield/12a", "--pga", "0.4", "--mass", "200",
              "--stiffness", "60000", "--out", str(out), "--level", "1.5"])
    assert not out.exists()


def test_a_record_at_another_step_is_resampled_to_the_models(predictor):
    fine = np.interp(np.arange(3000) * 0.01, np.arange(1500) * 0.02, record())  # [3000] at 0.01 s
    responses = predictor.predict(fine, 0.01, mass=200, stiffness=60e3)
    assert responses.shape == (1500, 1)
    np.testing.assert_array_equal(responses, predictor.predict(resample(fine, 0.01, 0.02), 0.02, mass=200,
                                                               stiffness=60e3))


def test_outside_the_training_ranges_is_refused_or_warned(predictor):
    with pytest.raises(ValueError, match=r"mass = 10000 kg outside the training range \[120, 240\].*"
                                         r"pass allow_extrapolation=True"):
        predictor.predict(record(), 0.02, mass=1e4, stiffness=60e3)
    with pytest.raises(ValueError, match="pga = 3 g outside"):
        predictor.predict(record(pga=3.0), 0.02, mass=200, stiffness=60e3)
    with pytest.warns(ExtrapolationWarning, match="extrapolating: mass = 10000 kg"):
        far = predictor.predict(record(), 0.02, mass=1e4, stiffness=60e3, allow_extrapolation=True)
    assert np.isfinite(far).all()
    with pytest.raises(ValueError, match="takes a structure by its inputs mass, stiffness, got height"):
        predictor.predict(record(), 0.02, height=1.6)
    assert np.abs(record(pga=3.0)).max() / G == pytest.approx(3.0)


def test_predict_many_pairs_records_with_structures_and_checks_every_pair_first(predictor):
    records = np.stack([record("farfield/12a", 0.4), record("farfield/12b", 0.6)])
    structures = [{"mass": 200, "stiffness": 60e3}, {"mass": 150, "stiffness": 40e3}]
    many = predictor.predict_many(records, 0.02, structures)
    assert many.shape == (2, 1500, 1)
    for i in range(2):
        np.testing.assert_allclose(many[i], predictor.predict(records[i], 0.02, **structures[i]), rtol=1e-6, atol=1e-9)
    with pytest.raises(ValueError) as refused:
        predictor.predict_many(records, 0.02, [structures[0], {"mass": 1e4, "stiffness": 40e3}])
    assert "sample 1 lies outside the training ranges: sample 1: mass = 10000 kg" in str(refused.value)
    assert "sample 0:" not in str(refused.value)
    with pytest.raises(ValueError, match="2 records but 1 structures"):
        predictor.predict_many(records, 0.02, structures[:1])
    with pytest.raises(ValueError, match="differ in length"):
        predictor.predict_many([records[0], records[1][:1000]], 0.02, structures)


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), re.MULTILINE | re.DOTALL)


@pytest.fixture(scope="module")
def docs_data(tmp_path_factory):
    return tmp_path_factory.mktemp("docs-data")


@pytest.mark.parametrize("doc", ["README.md", "docs/api.md"])
def test_the_documented_examples_run(doc, docs_data, tmp_path, monkeypatch):
    """Every python block of the file, in order, in one namespace, in an empty folder (their
    store is a folder there); then a check of what they computed."""
    import mlflow.tracking._tracking_service.utils as tracking_uri_state

    blocks = python_blocks(ROOT / doc)
    assert blocks, f"{doc} has no python block"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MCGRU_DATA_DIR", str(docs_data))
    monkeypatch.setattr(tracking_uri_state, "_tracking_uri", tracking_uri_state._tracking_uri)  # restored after
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(ROOT / doc), "exec"), namespace)
    # each file's own store (MLflow caches a store's engine by its URI: one relative URI in two folders is one store)
    assert (tmp_path / ("my-runs" if doc == "README.md" else "runs") / "mlflow.db").is_file()
    if doc == "README.md":
        assert namespace["displacement"].shape == (1500, 1)
    else:  # the column by its inputs predicts as by the features they derive to; the served model too
        np.testing.assert_allclose(namespace["by_inputs"], namespace["by_features"], rtol=1e-6)
        assert namespace["responses"].shape == (6, 1500, 1)
        np.testing.assert_allclose(namespace["served"]["displacement_m"][0], namespace["by_inputs"][:, 0], rtol=1e-6)
        assert "height = 1.6 m outside the training range" in namespace["refusal"]
    assert os.getcwd() == str(tmp_path)
