"""The simulator contract: declarations checked when a simulator is made, simulators found by name,
entry point or import path (one line when not), and the one runner of analyses in processes.

A whole simulator from outside mcgru, installed as a package and used by every command, is
tests/test_install.py's."""

from __future__ import annotations

import importlib.metadata
import math
import os
import re
import time

import numpy as np
import pytest

from mcgru import simulate
from mcgru.evaluation import Evaluation
from mcgru.simulate import Drift, Feature, Input, Response, Signature, runner
from mcgru.simulate.linear import SIMULATOR as LINEAR


def _signature(**changes) -> Signature:
    fields = dict(simulator="toy", inputs=(Input("span", "m"), Input("load", "N", bounds=(-1.0, 1.0))),
                  features=(Feature("span", "m"),), responses=(Response("sway", "m"),), drifts=(Drift("sway", "span"),))
    return Signature(**{**fields, **changes})


@pytest.mark.parametrize("changes, message", [
    ({"inputs": (Input("span", "m"), Input("span", "m"))}, "inputs ['span', 'span'] name one twice"),
    ({"responses": ()}, "declares no responses"),
    ({"drifts": (Drift("roof", "span"),)}, "drift response 'roof' is not one of its responses sway"),
    ({"drifts": (Drift("sway", "span", below="base"),)}, "drift below 'base' is not one of its responses sway"),
    ({"drifts": (Drift("sway", "height"),)}, "drift length 'height' is not one of its inputs span, load"),
    ({"features": (Feature("span", "mm"),)}, "input and feature span differ in unit (m vs mm)"),
])
def test_a_declaration_that_contradicts_itself_is_refused_naming_it(changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        _signature(**changes)


def test_quantities_check_their_names_scaling_and_bounds():
    with pytest.raises(ValueError, match="must be a Python identifier"):
        Input("storey height", "m")
    with pytest.raises(ValueError, match="scaling 'sqrt' is not valid; valid: linear, log"):
        Feature("mass", "kg", "sqrt")
    signature = _signature()
    assert signature.check_inputs({"span": 3, "load": -0.5}) == {"span": 3.0, "load": -0.5}
    with pytest.raises(ValueError, match="load = 2.0 N: must lie in \\(-1, 1\\)"):
        signature.check_inputs({"span": 3, "load": 2})
    with pytest.raises(ValueError, match="takes the inputs span, load: missing load; unknown mass"):
        signature.check_inputs({"span": 3, "mass": 2})
    assert signature.label({"span": 3.0, "load": 2e4}) == "span 3 m, load 20 kN"
    assert Signature.from_dict(signature.to_dict()) == signature and signature.headline == 0
    assert math.isinf(signature.to_dict()["inputs"][0]["bounds"][1])


def test_the_paper_cases_declare_what_eq_4_feeds_the_network():
    column = simulate.get("column")
    assert [f.name for f in column.features] == [f.name for f in LINEAR.features] == ["mass", "stiffness"]
    assert [f.scaling for f in column.features] == ["log", "log"] and LINEAR.features[0].scaling == "linear"
    assert column.drifts == (Drift("displacement", "height"),) and LINEAR.drifts == ()
    assert column.input_names == ("height", "axial_ratio") and column.inputs[0].table_column == "height_m"


@pytest.mark.parametrize("name, message", [
    ("tower", "unknown simulator 'tower'; valid choices: linear, bouc_wen, column, frame"),
    ("no_such_package.frames:SIMULATOR", "simulator 'no_such_package.frames:SIMULATOR' cannot be loaded: "
     "ModuleNotFoundError: No module named 'no_such_package'"),
    ("mcgru.simulate.linear:NOTHING", "cannot be loaded: AttributeError"),
    ("mcgru.simulate.linear:SDOF_INPUTS", "is a tuple, not an mcgru.simulate.Simulator"),
])
def test_a_simulator_that_does_not_resolve_is_refused_in_one_line(name, message):
    with pytest.raises(ValueError) as raised:
        simulate.get(name)
    assert message in str(raised.value) and "\n" not in str(raised.value)


def test_simulators_are_found_by_import_path_and_entry_point(monkeypatch):
    assert simulate.get("mcgru.simulate.linear:SIMULATOR") is LINEAR
    assert simulate.is_import_path("my_package.frames:SIMULATOR") and not simulate.is_import_path("frames")
    point = importlib.metadata.EntryPoint(name="frames", value="mcgru.simulate.bouc_wen:SIMULATOR",
                                          group=simulate.ENTRY_POINT_GROUP)
    monkeypatch.setattr(simulate, "entry_points", lambda: {"frames": point})
    assert simulate.get("frames") is simulate.get("bouc_wen")
    assert simulate.names() == ("linear", "bouc_wen", "column", "frame", "frames")


def test_inter_storey_drifts_are_the_floor_differences_over_their_storey_heights():
    """Two floors, drifts u1 / h1 and (u2 - u1) / h2: the histories by hand, and the largest
    |drift| is what the evaluation flags (a case's truncation drift of 1 %)."""
    two_storeys = Signature(
        "toy", inputs=(Input("h1", "m"), Input("h2", "m")), features=(Feature("h1", "m"),),
        responses=(Response("floor_1", "m"), Response("floor_2", "m")),
        drifts=(Drift("floor_1", "h1"), Drift("floor_2", "h2", below="floor_1")))
    u1 = np.array([[0.0, 0.02, -0.03], [0.0, 0.01, 0.01]])  # [sample, step] m
    u2 = np.array([[0.0, 0.05, -0.02], [0.0, 0.02, 0.04]])
    h1, h2 = np.array([4.0, 3.0]), np.array([3.0, 2.5])
    drifts = two_storeys.drift_histories(np.stack([u1, u2], axis=-1), {"h1": h1, "h2": h2})
    np.testing.assert_allclose(drifts[..., 0], u1 / h1[:, None])
    np.testing.assert_allclose(drifts[..., 1], (u2 - u1) / h2[:, None])
    assert Drift("floor_2", "h2", below="floor_1").label == "floor_2 - floor_1 / h2"
    assert Signature.from_dict(two_storeys.to_dict()) == two_storeys
    # sample 0 peaks at 1.001 x (0.05 - 0.02) / 3 = 1.001 % < 1.01 %; sample 1 at its upper storey,
    # (0.04 - 0.01) / 2.5 = 1.2 % (its first storey's 0.33 % alone would not be flagged)
    evaluation = Evaluation(metrics={}, prediction=np.stack([u1, u2], axis=-1) * [[[1.001]], [[1.0]]],
                            target=np.zeros((2, 3, 2)), valid_steps=np.array([3, 2]),
                            drift_length=np.stack([h1, h2], axis=1), truncation_drift=np.full(2, 0.0101),
                            status=np.zeros(2, int), ci=np.ones(2), structure_id=np.arange(2),
                            record_id=np.zeros(2, int), pga=np.full(2, 0.5), signature=two_storeys)
    assert evaluation.predicted_exceeded.tolist() == [False, True] and evaluation.exceeded.tolist() == [False, True]


def test_derive_must_give_one_row_of_every_feature():
    import dataclasses

    broken = dataclasses.replace(LINEAR, derive=lambda mass, stiffness: np.ones((len(mass), 3)))
    with pytest.raises(ValueError, match=r"derive returned shape \(2, 3\), not \[2, 2\] \(mass, stiffness\)"):
        broken.features_of({"mass": np.ones(2), "stiffness": np.ones(2)}, {})
    assert LINEAR.as_responses(np.zeros(5), "ok", 5).shape == (5, 1)
    with pytest.raises(ValueError, match=r"gave responses of shape \(5, 2\) for one analysis, not \[5, 1\]"):
        LINEAR.as_responses(np.zeros((5, 2)), "ok", 5)


def sway(ground_acceleration, dt, structure, *, scale):
    """A toy analysis for the runner: two responses of a structure given as a mapping."""
    return np.stack([ground_acceleration * structure["span"] * scale, ground_acceleration], axis=1), "ok", ""


def test_the_runner_takes_any_analysis_and_a_structure_as_a_mapping():
    ag = np.arange(12.0).reshape(3, 4)
    results = {row: (x, status) for row, x, status, _ in runner.run(
        sway, ag, 0.02, {"span": np.array([1.0, 2.0, 3.0])}, {"scale": 10.0}, time_limit_s=60, workers=2)}
    assert sorted(results) == [0, 1, 2] and {status for _, status in results.values()} == {"ok"}
    for row, (x, _) in results.items():
        np.testing.assert_array_equal(x, np.stack([ag[row] * (row + 1) * 10, ag[row]], axis=1))


def worker_pid(ground_acceleration, dt, structure, *, pause_s):
    """A toy analysis that answers with the id of the worker process that ran it."""
    time.sleep(pause_s)
    return np.full(ground_acceleration.shape, float(os.getpid())), "ok", ""


def test_the_runner_starts_one_worker_per_core_this_process_may_use():
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        pytest.skip("one core: the affinity and the machine give the same pool")
    os.sched_setaffinity(0, cores[:1])  # as `taskset -c 0` or a SLURM share of one core
    try:
        pids = {int(x[0]) for _, x, _, _ in runner.run(
            worker_pid, np.zeros((4, 3)), 0.02, {"span": np.ones(4)}, {"pause_s": 0.5}, time_limit_s=60)}
    finally:
        os.sched_setaffinity(0, cores)
    assert len(pids) == 1, f"{len(pids)} workers on one core"
