"""The limits of a prediction (issue 33): the served model, `Predictor.predict` / `predict_many` /
`prepare` (and so `mcgru predict`) refuse a step, a record, a row count or a structure past the
limits of `mcgru.prediction.predictor`, or not finite, before any record is resampled, any
feature derived or the network run, each with one line naming the value, the limit and the
valid range; the served model answers every bad request with MLflow's INVALID_PARAMETER_VALUE
(HTTP 400) and an internal error with INTERNAL_ERROR (500), one line and no traceback; OpenSees'
derivations are serialised (8 threads give the serial answers) and each distinct structure of a
call is derived once; the model carries its mcgru as a wheel. A tiny linear smoke model (one
training, no training per example) serves the property-based test."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import threading
import time
import warnings
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from unittest import mock

import mlflow
import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

import mcgru
from mcgru.data import cases
from mcgru.prediction import ExtrapolationWarning, Predictor, serving
from mcgru.prediction import predictor as predictor_module
from mcgru.simulate import column
from mcgru.units import G

pytestmark = pytest.mark.usefixtures("one_thread")

COLUMNS = ["ground_acceleration", "dt", "mass", "stiffness"]


@pytest.fixture(scope="module")
def linear(tmp_path_factory):
    """The linear smoke training of a store of this module's own: its registered model's folder,
    loaded as MLflow loads it (`mlflow.pyfunc.load_model`), and its predictor."""
    root = tmp_path_factory.mktemp("limits")
    uri = f"sqlite:///{root}/mlflow.db"
    mcgru.train("linear", preset="smoke", tracking={"tracking_uri": uri}, data={"data_dir": str(root / "data")})
    [version] = MlflowClient(uri).search_model_versions("name = 'mcgru-linear-mcgru'")
    folder = Path(version.source.removeprefix("file://"))
    model = mlflow.pyfunc.load_model(str(folder))
    return model, model.unwrap_python_model().predictor, folder


def good_row(predictor, **changes) -> dict:
    """A request row within the training ranges (a 30 s sine at the middle of the training PGAs)."""
    ground = np.mean(predictor.ranges["pga"]) * G * np.sin(np.arange(1500) * 0.3)
    return {"ground_acceleration": ground.tolist(), "dt": 0.02, "mass": predictor.ranges["inputs"]["mass"][0],
            "stiffness": predictor.ranges["inputs"]["stiffness"][0], **changes}


def refusal(call) -> MlflowException:
    with pytest.raises(MlflowException) as refused:
        call()
    return refused.value


@pytest.fixture
def no_work():
    """Resampling, deriving and the network fail the test: a refusal must come before any."""
    def forbidden(*args, **kwargs):
        raise AssertionError("work done before the request was checked")

    with mock.patch.object(Predictor, "at_model_step", forbidden), \
            mock.patch.object(Predictor, "responses", forbidden), \
            mock.patch("mcgru.simulate.Simulator.features_of", forbidden):
        yield


CRAFTED = {  # a change of the good row -> what the one-line refusal names
    "dt 2000 s": ({"dt": 2000.0}, "dt = 2000 s is above the limit 0.1 s; valid: [0.0001, 0.1] s"),
    "dt 0": ({"dt": 0.0}, "dt = 0 s is below the limit 0.0001 s; valid: [0.0001, 0.1] s"),
    "dt negative": ({"dt": -0.02}, "dt = -0.02 s is below the limit 0.0001 s"),
    "dt inf": ({"dt": math.inf}, "dt = inf s is not finite; valid: [0.0001, 0.1] s"),
    "dt nan": ({"dt": math.nan}, "dt = nan s is not finite"),
    "a record of 10^6 steps": ({"ground_acceleration": [0.1] * 10**6},
                               "ground_acceleration has 1000000 samples, above the limit 100000"),
    "NaN in the record": ({"ground_acceleration": [0.0] * 7 + [math.nan] + [0.1] * 1492},
                          "ground_acceleration[7] = nan is not finite"),
    "inf in the record": ({"ground_acceleration": [0.0, math.inf] * 750}, "ground_acceleration[1] = inf"),
    "a record of 601 s": ({"ground_acceleration": [0.1] * 6010, "dt": 0.1},
                          "the record lasts 6010 x 0.1 s = 601 s, above the limit 600 s"),
    "a step that does not resample": ({"dt": 0.0200108}, "dt = 0.0200108 s does not resample to the model's 0.02 s"),
    "a NaN structure": ({"mass": math.nan}, "mass = nan kg: must lie in (0, inf)"),
    "a negative structure": ({"stiffness": -1.0}, "stiffness = -1.0 N/m: must lie in (0, inf)"),
    "a structure 1e6 times the training's": ({"mass": 1.2e8}, "mass = 1.2e+08 kg lies beyond the limit of "
                                             "extrapolation; valid: [1.2, 24000] kg"),
    "a PGA of 10^6 g": ({"ground_acceleration": [0.0, 1e6 * G] * 750}, "pga = 1e+06 g lies beyond the limit"),
}


@pytest.mark.parametrize("crafted", CRAFTED)
def test_a_crafted_request_is_refused_in_one_line_before_any_work(linear, crafted, no_work):
    model, predictor, _ = linear
    changes, reason = CRAFTED[crafted]
    row = good_row(predictor, **changes)
    started = time.perf_counter()
    for params in (None, {"allow_extrapolation": True}):  # past a limit is refused even then
        err = refusal(lambda: model.predict(pd.DataFrame([row]), params=params))
        assert err.error_code == "INVALID_PARAMETER_VALUE" and reason in err.message, err.message
        assert "\n" not in err.message and err.__cause__ is None
        with pytest.raises(ValueError, match="^" + re.escape(reason)):
            predictor.predict(row["ground_acceleration"], row["dt"], mass=row["mass"], stiffness=row["stiffness"],
                              allow_extrapolation=params is not None)
    assert time.perf_counter() - started < 2.0  # a 10^6-sample list into a DataFrame is most of it


def test_mcgru_predict_refuses_an_at2_record_past_the_limits_before_resampling_it(linear, tmp_path, capsys):
    from mcgru.cli import main
    from mcgru.data import groundmotions

    _, predictor, _ = linear
    path = groundmotions.write_at2(tmp_path / "slow.AT2", np.sin(np.arange(400) * 0.3), 2.0)  # dt 2 s
    structure = ["--mass", str(predictor.ranges["inputs"]["mass"][0]),
                 "--stiffness", str(predictor.ranges["inputs"]["stiffness"][0])]
    with mock.patch("mcgru.data.groundmotions.resample_poly", side_effect=AssertionError("resampled")):
        assert main(["predict", predictor.source, "--record", str(path), "--pga", "0.3", *structure,
                     "--out", str(tmp_path / "out.csv")]) == 2
    assert f"{path}: dt = 2 s is above the limit 0.1 s; valid: [0.0001, 0.1] s" in capsys.readouterr().err
    assert not (tmp_path / "out.csv").exists()


def test_the_count_of_rows_and_of_steps_is_bounded_before_any_work(linear, no_work):
    model, predictor, _ = linear
    row = good_row(predictor)
    err = refusal(lambda: model.predict(pd.DataFrame([row] * 1001)))
    assert err.message == "the request has 1001 rows; valid: 1 to 1000 rows per request"
    with pytest.raises(ValueError, match=r"^1001 samples are above the limit 1000; valid: 1 to 1000 samples"):
        predictor.predict_many([row["ground_acceleration"]] * 1001, 0.02, [{"mass": 150, "stiffness": 4e4}] * 1001)
    with pytest.raises(ValueError, match=r"^no samples; valid: 1 to 1000"):
        predictor.predict_many([], 0.02, [])
    long = good_row(predictor, ground_acceleration=[0.1] * 60_000, dt=0.01)  # 30,000 steps at 0.02 s each
    err = refusal(lambda: model.predict(pd.DataFrame([long] * 101)))
    assert err.message == ("the records come to 3030000 steps at the model's 0.02 s, above the limit 3000000; "
                           "valid: up to 3000000 steps per call (split them)")
    err = refusal(lambda: model.predict(pd.DataFrame([row, good_row(predictor, dt=5000.0)])))
    assert err.message.startswith("row 1: dt = 5000 s is above the limit 0.1 s")  # which row


def test_a_bad_request_of_any_kind_is_a_one_line_400(linear):
    """The model's own predict, as MLflow calls it after the schema (and as a caller could
    without it): a missing column, a value of the wrong type or shape, a bad param."""
    model, predictor, _ = linear
    surrogate = model.unwrap_python_model()
    row = good_row(predictor)
    cases_ = {
        "the request lacks the column(s) dt; valid: the columns ground_acceleration, dt, mass, stiffness":
            (pd.DataFrame([row]).drop(columns=["dt"]), None),
        "dt = 'abc' is not a number; valid: a number (s)": (pd.DataFrame([{**row, "dt": "abc"}]), None),
        "ground_acceleration = None is not a record": (pd.DataFrame([{**row, "ground_acceleration": None}]), None),
        "ground_acceleration has the shape [2, 750]":
            (pd.DataFrame([{**row, "ground_acceleration": np.zeros((2, 750))}]), None),
        "mass = [1, 2] is not a number; valid: a number (kg)": (pd.DataFrame([{**row, "mass": [1, 2]}]), None),
        "ground_acceleration holds values that are not numbers":
            (pd.DataFrame([{**row, "ground_acceleration": ["a"] * 10}]), None),
        "the param allow_extrapolation = 'yes' is not valid; valid: true or false":
            (pd.DataFrame([row]), {"allow_extrapolation": "yes"}),
        "the request is a dict, not a table": ({"dt": [0.02]}, None),
    }
    for reason, (request, params) in cases_.items():
        err = refusal(lambda: surrogate.predict(None, request, params))
        assert err.error_code == "INVALID_PARAMETER_VALUE" and reason in err.message, (reason, err.message)
        assert "\n" not in err.message and err.__cause__ is None and err.__suppress_context__


def test_an_internal_error_is_a_one_line_500_without_its_traceback(linear, caplog):
    model, predictor, _ = linear

    def broken(*args, **kwargs):
        raise RuntimeError("in /home/someone/secret/path.py, line 3")

    with mock.patch.object(Predictor, "responses", broken):
        err = refusal(lambda: model.predict(pd.DataFrame([good_row(predictor)])))
    assert err.error_code == "INTERNAL_ERROR" and err.get_http_status_code() == 500
    assert err.message == "the mcgru model failed on this request (RuntimeError); the server's log has the details"
    assert "stack_trace" not in json.loads(err.serialize_as_json()) and err.__cause__ is None
    assert "secret/path.py" in caplog.text  # the server's log has it, the answer not


def test_nan_or_infinite_features_are_refused_even_with_extrapolation():
    """By the network's features (the column's mass and stiffness): the structure given, and
    one whose features derive to something that is not finite."""
    from mcgru.prediction import structure_of

    signature = cases.signature("column")
    for mass, stiffness in ((math.nan, 1e7), (1e5, math.inf), (-1e5, 1e7)):
        with pytest.raises(ValueError, match=r"(mass|stiffness) = .* is not valid; valid: a finite number > 0"):
            structure_of(signature, {"mass": mass, "stiffness": stiffness})
    with mock.patch.object(column, "_properties", lambda *args: (1e5, math.nan, 1.0)):
        with pytest.raises(ValueError, match=r"^height 1.6 m, axial_ratio 0.38 derives to stiffness = nan N/m"):
            structure_of(signature, {"height": 1.6, "axial_ratio": 0.38})


def test_a_column_far_beyond_its_training_is_refused_before_opensees_builds_it():
    """A column of height 1e-300 m would end the process inside OpenSees (a zero-length element)."""
    from mcgru.prediction import structure_of

    signature = cases.signature("column")
    ranges = {"inputs": {"height": [0.8, 0.8], "axial_ratio": [0.3, 0.3]},
              "features": {"mass": [1e5, 1e5], "stiffness": [1e7, 1e7]}, "pga": [0.2, 0.2]}
    with mock.patch("mcgru.simulate.Simulator.features_of", side_effect=AssertionError("derived")):
        with pytest.raises(ValueError, match=r"^height = 1e-300 m lies beyond the limit of extrapolation; "
                                             r"valid: \[0.008, 80\] m, 100 times beyond the training range "
                                             r"\[0.8, 0.8\] m \(refused even with extrapolation allowed\)"):
            structure_of(signature, {"height": 1e-300, "axial_ratio": 0.3}, ranges=ranges)


COLUMNS_8 = [{"height": round(0.7 + 0.11 * i, 3), "axial_ratio": round(0.12 + 0.07 * i, 3)} for i in range(8)]


def test_eight_threads_deriving_columns_at_once_get_the_serial_answers():
    """OpenSees keeps one model per process: without the lock two derivations build and wipe
    each other's (seen: 2 to 6 of 8 wrong, by up to the factor between two columns, in each of
    10 tries). Each try starts from an empty cache of the column's properties, so every thread
    builds its model. OpenSees' results vary in their last bits with the model built before
    (serially too), hence the 1e-9."""
    from mcgru.prediction import structure_of

    signature = cases.signature("column")
    column._properties.cache_clear()
    serial = [structure_of(signature, s).features for s in COLUMNS_8]
    for _ in range(3):
        column._properties.cache_clear()
        start = threading.Barrier(len(COLUMNS_8))

        def derive(structure):
            start.wait()
            return structure_of(signature, structure).features

        with ThreadPoolExecutor(len(COLUMNS_8)) as pool:
            concurrent = list(pool.map(derive, COLUMNS_8))
        for got, expected in zip(concurrent, serial):
            assert got == pytest.approx(expected, rel=1e-9)


def test_the_lock_is_held_while_a_simulator_derives():
    from mcgru.prediction import structure_of

    held = []
    real = column._properties

    def properties(*args):
        held.append(predictor_module.DERIVE_LOCK.locked())
        return real.__wrapped__(*args)  # the model build itself, not the cache

    with mock.patch.object(column, "_properties", properties):
        structure_of(cases.signature("column"), COLUMNS_8[0])
    assert held == [True]


def test_each_distinct_structure_of_a_call_is_derived_once(linear):
    _, predictor, _ = linear
    row = good_row(predictor)
    structures = [{"mass": 150.0, "stiffness": 4e4}, {"mass": 200.0, "stiffness": 5e4}] * 3
    from mcgru.simulate import Simulator

    with mock.patch.object(Simulator, "features_of", autospec=True, side_effect=Simulator.features_of) as derives:
        many = predictor.predict_many([row["ground_acceleration"]] * 6, 0.02, structures)
    assert derives.call_count == 2 and many.shape == (6, 1500, 1)
    np.testing.assert_array_equal(many[0], many[2])


def test_the_model_carries_its_mcgru_as_a_wheel_that_installs(linear, tmp_path):
    """Its requirements name the wheel in the model (never `mcgru==...` from a registry); the
    wheel installs without an index and imports with its configs."""
    _, _, folder = linear
    requirements = (folder / "requirements.txt").read_text().split()
    [wheel] = [r for r in requirements if r.startswith("wheels/")]
    assert not [r for r in requirements if r.startswith("mcgru")], requirements
    assert (folder / wheel).is_file() and Path(wheel).name.startswith(f"mcgru-{mcgru.__version__}+")
    with zipfile.ZipFile(folder / wheel) as archive:
        names = archive.namelist()
        metadata = archive.read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert {"mcgru/prediction/predictor.py", "mcgru/configs/records.yaml", "mcgru/models/_cpu_scan.cpp"} <= set(names)
    assert "Requires-Dist: torch>=2.4" in metadata
    assert serving.package_wheel(tmp_path).read_bytes() == (folder / wheel).read_bytes()  # reproducible
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index", "--target", str(target),
                    str(folder / wheel)], check=True, timeout=120)
    code = ("import mcgru; from mcgru.platform import resources; from mcgru.data import cases; "
            "print(mcgru.__file__, resources.config_path('records.yaml').is_file(), 'column' in cases.CASES)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(target / "mcgru" / "__init__.py"), "True", "True"]


# --- property-based: every input predicts or is refused cleanly ------------------------------

def mostly(valid, wild):
    """``valid`` 4 times in 5, else ``wild`` (shrinking towards ``valid``)."""
    return st.integers(0, 4).flatmap(lambda k: wild if k == 4 else valid)


WILD = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e300, -1e300, -1.0]))
STEPS = mostly(st.sampled_from([0.02, 0.01, 0.005, 0.025, 0.04]),
               st.one_of(st.sampled_from([2000.0, 0.0, -0.02, 1e-9, 0.0200108]), WILD))
SINES = st.tuples(st.integers(2, 3000), st.floats(0.25, 0.95)).map(  # length, PGA (g) within the training's
    lambda n_pga: (n_pga[1] * G * np.sin(np.arange(n_pga[0]) * 0.3 + 1.0)).tolist())
RECORDS = mostly(SINES, st.one_of(st.lists(st.floats(-30.0, 30.0), max_size=300), st.lists(WILD, max_size=50),
                                  st.sampled_from([None, 1.5, "a record", [[0.1, 0.2], [0.3, 0.4]]])))
ROWS = st.fixed_dictionaries({"ground_acceleration": RECORDS, "dt": STEPS,
                              "mass": mostly(st.floats(120.0, 240.0), WILD),  # within the training ranges
                              "stiffness": mostly(st.floats(3e4, 6.5e4), WILD)})
DROPPED = mostly(st.just(frozenset()), st.frozensets(st.sampled_from(COLUMNS), min_size=1, max_size=2))


def predicts_or_refuses(linear, rows, dropped, allow) -> None:
    """The served model (MLflow's schema, then mcgru's) either predicts every row, finite, at the
    model's step, or refuses with INVALID_PARAMETER_VALUE: one line of mcgru's, or MLflow's
    schema refusal."""
    model, predictor, _ = linear
    request = pd.DataFrame(rows, columns=COLUMNS).drop(columns=sorted(dropped))
    try:
        answer = model.predict(request, params={"allow_extrapolation": allow})
    except MlflowException as err:
        assert err.error_code == "INVALID_PARAMETER_VALUE", err.message
        if err.error_class == "SCHEMA_ENFORCEMENT_FAILED":  # MLflow's own (it prints the request)
            event("refused by MLflow's schema")
        else:
            assert "\n" not in err.message and 0 < len(err.message) <= 500, err.message
            event(f"refused: {err.message.split(' ')[0]}")
        return
    event("predicted")
    assert len(answer) == len(rows) >= 1 and not dropped
    for row, history in zip(rows, answer["displacement_m"]):
        steps = math.ceil(len(row["ground_acceleration"]) * row["dt"] / predictor.dt - 1e-9)
        assert len(history) == steps and np.isfinite(history).all()


REQUESTS = {"rows": mostly(st.lists(ROWS, min_size=1, max_size=3), st.lists(ROWS, max_size=0)), "dropped": DROPPED,
            "allow": st.booleans()}
FIXTURE_ONCE = [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]  # the module's model, built once


@settings(max_examples=50, deadline=500, suppress_health_check=FIXTURE_ONCE)
@given(**REQUESTS)
def test_any_request_predicts_or_is_refused_cleanly(linear, rows, dropped, allow):
    predicts_or_refuses(linear, rows, dropped, allow)


@pytest.mark.long
@settings(max_examples=2000, deadline=500, suppress_health_check=FIXTURE_ONCE)
@given(**REQUESTS)
def test_any_request_predicts_or_is_refused_cleanly_fuzzed_longer(linear, rows, dropped, allow):
    predicts_or_refuses(linear, rows, dropped, allow)


# --- end to end: a real `mlflow models serve` of a column model --------------------------------

@pytest.fixture(scope="module")
def column_model(tmp_path_factory):
    """The column's smoke training (one column: height 0.8 m, axial ratio 0.3, 0.2 g) in a
    store of its own: (tracking URI, checkpoint, root)."""
    from mcgru import tracking
    from mcgru.config import load_config
    from mcgru.training import train

    root = tmp_path_factory.mktemp("served-column")
    uri = f"sqlite:///{root}/mlflow.db"
    config = load_config("column", "mcgru", "smoke", [f"tracking.tracking_uri={uri}", f"data.data_dir={root / 'data'}"])
    metrics = train(config)
    return uri, tracking.Store.from_config(config).checkpoint_dir / metrics["run_id"] / "best.pt", root


def column_request(record, rows, dt: float = 0.02, **params) -> dict:
    """The JSON of a request: ``record`` at step ``dt`` under each (height, axial ratio) of ``rows``."""
    columns = ["ground_acceleration", "dt", "height", "axial_ratio"]
    return {"dataframe_split": {"columns": columns, "data": [[record, dt, *row] for row in rows]},
            **({"params": params} if params else {})}


def test_a_served_model_refuses_crafted_requests_quickly_survives_them_and_serialises_opensees(column_model):
    """`mlflow models serve --env-manager local`: each crafted request is a 400 with mcgru's one
    line (or MLflow's schema refusal) and no traceback, in under a second (the 10^6-sample
    record: MLflow's own parsing of its 20 MB takes about a second of it); the server answers a
    good request after them; 8 requests at once, 8 columns new to the server each, give what
    the Python API gives one by one."""
    from test_serving import model_server, post  # tests/test_serving.py's server and client

    from mcgru.data.groundmotions import load_set

    uri, checkpoint, root = column_model
    farfield = load_set("farfield")
    record = (0.2 * farfield.acceleration[farfield.ids.index("farfield/12a")]).tolist()  # m/s², the training PGA
    good = column_request(record, [[0.8, 0.3]])
    crafted = {
        "dt 2000": (column_request(record, [[0.8, 0.3]], 2000.0), "dt = 2000 s is above the limit 0.1 s"),
        "a record of 10^6 steps": (column_request([0.1] * 10**6, [[0.8, 0.3]]), "has 1000000 samples"),
        "NaN in the record": (column_request([0.1, math.nan] * 750, [[0.8, 0.3]]), "ground_acceleration[1] = nan"),
        "dt 0": (column_request(record, [[0.8, 0.3]], 0.0), "dt = 0 s is below the limit"),
        "dt negative": (column_request(record, [[0.8, 0.3]], -0.02), "dt = -0.02 s is below the limit"),
        "a missing column": ({"dataframe_split": {"columns": ["ground_acceleration", "dt", "height"],
                                                  "data": [[record, 0.02, 0.8]]}}, "missing inputs ['axial_ratio']"),
        "a NaN input": (column_request(record, [[math.nan, 0.3]], allow_extrapolation=True), "height = nan m"),
        "a column that would end OpenSees": (column_request(record, [[1e-300, 0.3]], allow_extrapolation=True),
                                             "height = 1e-300 m lies beyond the limit of extrapolation"),
    }
    structures = [[round(0.6 + 0.013 * k, 4), round(0.15 + 0.004 * k, 4)] for k in range(64)]  # none derived yet
    requests = [column_request(record, structures[8 * i:8 * i + 8], allow_extrapolation=True) for i in range(8)]
    expected = []
    with warnings.catch_warnings():  # extrapolating, as the requests allow
        warnings.simplefilter("ignore", ExtrapolationWarning)
        serial = mcgru.load(checkpoint)
        for request in requests:
            rows = request["dataframe_split"]["data"]
            expected.append(serial.predict_many([r[0] for r in rows], 0.02, [{"height": r[2], "axial_ratio": r[3]}
                                                                             for r in rows], allow_extrapolation=True))
    with model_server("models:/mcgru-column-mcgru/1", uri, root) as url:
        for name, (request, reason) in crafted.items():
            started = time.perf_counter()
            status, answer = post(url, request)
            elapsed = time.perf_counter() - started
            assert status == 400 and reason in answer["message"], (name, answer)
            assert "stack_trace" not in answer and "Traceback" not in answer["message"], (name, answer)
            assert elapsed < (10.0 if "10^6" in name else 1.0), (name, elapsed)
        status, answer = post(url, good)
        assert status == 200 and len(answer["predictions"][0]["displacement_m"]) == 1500
        with ThreadPoolExecutor(len(requests)) as pool:
            answers = list(pool.map(lambda request: post(url, request), requests))
    for (status, answer), responses in zip(answers, expected):
        assert status == 200, answer
        served = np.array([p["displacement_m"] for p in answer["predictions"]])  # [8, 1500]
        np.testing.assert_allclose(served, responses[:, :, 0], rtol=1e-5, atol=1e-9)
