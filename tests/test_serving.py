"""The MLflow model: every training of a smoke comparison (the session's `comparison` runs)
registered its best model as `mcgru-<case>-<model>`, with a signature, an input example and the
checkpoint; `mlflow models serve -m models:/...` (local environment manager, a free port)
answers a request as `mcgru predict` answers the same record and structure, and refuses one
outside the training ranges with the reason."""

from __future__ import annotations

import contextlib
import json
import os
import sys
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from mlflow.models import Model
from servers import free_port, serving

import mcgru
from mcgru.cli import main


def model_folder(version) -> Path:
    """The local folder of a registered model version (its storage location, a file URI)."""
    return Path(urllib.parse.urlparse(version.source).path)


@contextlib.contextmanager
def model_server(model_uri: str, tracking_uri: str, root: Path) -> Iterator[str]:
    """`mlflow models serve -m MODEL_URI --env-manager local` on 127.0.0.1 and a free port, the
    registry read from ``tracking_uri``; yields its URL; stopped (its process group) after."""
    port = free_port()
    bin_dir = str(Path(sys.executable).parent)  # mlflow runs uvicorn from PATH
    url = f"http://127.0.0.1:{port}"
    with serving([sys.executable, "-m", "mlflow", "models", "serve", "-m", model_uri, "--env-manager", "local",
                  "--host", "127.0.0.1", "--port", str(port)], f"{url}/ping", root / "serve.log",
                 "mlflow models serve", cwd=root, start_s=180,
                 env={**os.environ, "MLFLOW_TRACKING_URI": tracking_uri,
                      "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}):
        yield url


def post(url: str, body: dict) -> tuple[int, dict]:
    request = urllib.request.Request(f"{url}/invocations", data=json.dumps(body).encode(),
                                     headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=60) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def test_every_training_registers_its_model_with_a_signature_and_an_input_example(comparison):
    assert comparison.code == 0
    for model, run in comparison.children.items():
        [version] = comparison.client.search_model_versions(f"name = 'mcgru-bouc_wen-{model}'")
        assert (str(version.version), version.run_id) == ("1", run.info.run_id)
        folder = model_folder(version)
        saved = Model.load(folder)
        assert saved.signature.inputs.input_names() == ["ground_acceleration", "dt", "mass", "stiffness"]
        assert saved.signature.outputs.input_names() == ["displacement_m", "displacement_m_lo", "displacement_m_hi",
                                                         "novelty", "dt"]
        assert [p.name for p in saved.signature.params] == ["allow_extrapolation"]
        example = json.loads((folder / "serving_input_example.json").read_text())["dataframe_split"]
        assert example["columns"] == ["ground_acceleration", "dt", "mass", "stiffness"]
        assert len(example["data"][0][0]) == 1500 and example["data"][0][1] == 0.02
        assert (folder / "artifacts" / "best.pt").is_file()


def test_mlflow_serves_the_registered_model_as_mcgru_predict_answers(comparison, tmp_path):
    run_id = comparison.children["mcgru"].info.run_id
    uri = f"sqlite:///{comparison.root}/mlflow.db"
    ranges = mcgru.load(run_id, tracking_uri=uri).ranges
    mass, stiffness = ranges["features"]["mass"][0], ranges["features"]["stiffness"][0]
    pga = ranges["pga"][0]
    out = tmp_path / "cli.csv"
    assert main(["predict", run_id, "--tracking-uri", uri, "--record", "farfield/12a", "--pga", repr(pga),
                 "--mass", repr(mass), "--stiffness", repr(stiffness), "--out", str(out)]) == 0
    cli = np.loadtxt(out, delimiter=",", skiprows=1)  # time_s, ground_acceleration_m_s2, displacement_m, _lo, _hi
    columns = ["ground_acceleration", "dt", "mass", "stiffness"]
    request = {"dataframe_split": {"columns": columns, "data": [[cli[:, 1].tolist(), 0.02, mass, stiffness]]}}
    far = {"dataframe_split": {"columns": columns, "data": [[cli[:, 1].tolist(), 0.02, 10 * mass, stiffness]]}}
    [version] = comparison.client.search_model_versions("name = 'mcgru-bouc_wen-mcgru'")
    example = json.loads((model_folder(version) / "serving_input_example.json").read_text())

    with model_server("models:/mcgru-bouc_wen-mcgru/1", uri, tmp_path) as url:
        status, answer = post(url, request)
        assert status == 200, answer
        [prediction] = answer["predictions"]
        assert prediction["dt"] == 0.02
        np.testing.assert_allclose(prediction["displacement_m"], cli[:, 2], rtol=1e-6, atol=1e-9)
        lower, upper = np.array(prediction["displacement_m_lo"]), np.array(prediction["displacement_m_hi"])
        assert np.all(lower < cli[:, 2]) and np.all(cli[:, 2] < upper)  # the band holds the point prediction
        np.testing.assert_allclose(np.stack([lower, upper], 1), cli[:, 3:5], rtol=1e-6, atol=1e-9)
        assert prediction["novelty"] >= 0

        status, refused = post(url, far)
        assert status == 400 and "outside the training range" in refused["message"], refused
        assert "pass the param allow_extrapolation=true" in refused["message"]
        status, allowed = post(url, {**far, "params": {"allow_extrapolation": True}})
        assert status == 200 and len(allowed["predictions"][0]["displacement_m"]) == 1500

        status, answer = post(url, example)  # the logged input example is a valid request as it is
        assert status == 200 and len(answer["predictions"][0]["displacement_m"]) == 1500


def test_a_store_that_refuses_the_registration_still_gets_the_model(comparison, tmp_path):
    """A registry that refuses (a store without one) leaves the logged model, loadable, and a
    warning saying it is not registered (a run of a store of its own, the comparison's model)."""
    import mlflow
    from mlflow.entities import LoggedModelStatus
    from mlflow.exceptions import MlflowException

    from mcgru import tracking
    from mcgru.config import TrackingConfig
    from mcgru.prediction import serving
    from mcgru.training import datamodule

    source = tracking.Store.from_config(TrackingConfig(tracking_uri=f"sqlite:///{comparison.root}/mlflow.db"))
    run_id = comparison.children["mcgru"].info.run_id
    checkpoint = tracking.download(source, run_id, tracking.CHECKPOINT_ARTIFACT)
    dm = datamodule(tracking.run_config(source, run_id), scalers=mcgru.load(checkpoint).module.scalers)
    dm.setup("test")
    store = tracking.Store.from_config(TrackingConfig(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db"))
    client = store.client()
    own_run = client.create_run(store.experiment_id("mcgru")).info.run_id

    def refuse(*args, **kwargs):
        raise MlflowException("this store has no model registry")

    client.create_registered_model = refuse
    with pytest.warns(RuntimeWarning, match="is logged .* but not registered as mcgru-bouc_wen-mcgru: this store"):
        model_uri = serving.log_model(client, own_run, checkpoint, dm)
    assert model_uri.startswith("models:/m-")
    logged = client.get_logged_model(model_uri.removeprefix("models:/"))
    assert logged.source_run_id == own_run and logged.status == LoggedModelStatus.READY
    assert client.search_registered_models() == []
    example = serving.input_example(mcgru.load(checkpoint), dm)
    served = mlflow.pyfunc.load_model(logged.artifact_location).predict(example)
    assert len(served["displacement_m"][0]) == 1500
