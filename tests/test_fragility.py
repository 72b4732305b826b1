"""Fragility curves (`mcgru fragility`, issue 36): the lognormal maximum-likelihood fit recovers a
known fragility from stripes drawn from it; on the column's smoke model the study runs end to
end with the simulator's check, and its two sides agree exactly when the surrogate's peak drifts
are the simulator's own; stripes outside the trained range are refused in one line, before any
analysis."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from scipy import stats

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import load_config
from mcgru.data.groundmotions import write_at2
from mcgru.fragility import fit, latest_run, study
from mcgru.fragility.report import MODEL_RUN_TAG

pytestmark = pytest.mark.usefixtures("one_thread")

STRIPES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)


def draw(theta: float, beta: float, n: int, rng) -> np.ndarray:
    """How many of n analyses at each of `STRIPES` pass a state of fragility (θ, β)."""
    return rng.binomial(n, stats.norm.cdf(np.log(np.array(STRIPES) / theta) / beta))


def test_the_fit_recovers_theta_and_beta_from_exact_counts():
    p = stats.norm.cdf(np.log(np.array(STRIPES) / 0.3) / 0.4)
    curve = fit.fit(STRIPES, [1000] * 6, 1000 * p)
    assert curve.theta == pytest.approx(0.3, rel=1e-4) and curve.beta == pytest.approx(0.4, rel=1e-3)
    assert curve.probability([0.3])[0] == pytest.approx(0.5, abs=1e-4)


def test_the_fit_recovers_theta_and_beta_within_sampling_error():
    """Stripes of 44 records (the far-field set), drawn 100 times from θ = 0.3 g, β = 0.4: the
    estimates centre on the truth within 3 standard errors of their mean, and one draw of 5000
    analyses a stripe lies within a few per cent."""
    rng = np.random.default_rng(36)
    curves = [fit.fit(STRIPES, [44] * 6, draw(0.3, 0.4, 44, rng)) for _ in range(100)]
    log_theta = np.log([c.theta for c in curves])
    beta = np.array([c.beta for c in curves])
    assert abs(log_theta.mean() - math.log(0.3)) < 3 * log_theta.std() / math.sqrt(100) + 0.005
    assert abs(beta.mean() - 0.4) < 3 * beta.std() / math.sqrt(100) + 0.02  # the MLE of β is biased low by ~1/n
    large = fit.fit(STRIPES, [5000] * 6, draw(0.3, 0.4, 5000, rng))
    assert large.theta == pytest.approx(0.3, rel=0.02) and large.beta == pytest.approx(0.4, abs=0.02)


def test_stripes_that_do_not_determine_a_curve_give_nan_and_say_why():
    assert "no analysis" in fit.fit(STRIPES, [10] * 6, [0] * 6).note
    assert "every analysis" in fit.fit(STRIPES, [10] * 6, [10] * 6).note
    assert "two stripes" in fit.fit([0.2], [10], [5]).note
    assert math.isnan(fit.fit([0.2], [10], [5]).probability([0.2])[0])
    separated = fit.fit([0.1, 0.2, 0.3], [10] * 3, [0, 10, 10])
    assert separated.beta == fit.BETA_BOUNDS[0] and separated.theta == pytest.approx(math.sqrt(0.1 * 0.2))
    assert "separate" in separated.note
    one_stripe = fit.fit(STRIPES, [44] * 6, [0, 0, 0, 0, 0, 6])  # the frame's CP: passes at the top stripe alone
    assert one_stripe.note == fit.UNDETERMINED and math.isfinite(one_stripe.theta)
    assert fit.fit(STRIPES, [44] * 6, [0, 0, 0, 0, 2, 6]).note == ""  # two stripes with passes: determined


def test_damage_levels_counts_and_agreement():
    drift = np.array([[[0.005, 0.015], [0.03, np.nan]]])  # [S=1, J=2, M=2]
    thresholds = [0.01, 0.02]
    assert study.damage_levels(drift, thresholds).tolist() == [[[0, 1], [2, -1]]]
    analyses, passed = study.counts(drift, thresholds)
    assert analyses.tolist() == [[2, 1]] and passed.tolist() == [[[1, 1], [1, 0]]]
    other = np.array([[[0.002, 0.025], [0.03, 0.04]]])
    assert study.agreement(drift, other, thresholds).tolist() == [pytest.approx(2 / 3)]


def test_every_case_with_damage_states_declares_rising_drifts_up_to_its_truncation_drift():
    from mcgru.data import cases

    for case in ("column", "frame"):
        states = study.damage_states(case)
        drifts = [s.drift for s in states]
        assert drifts == sorted(drifts) and drifts[-1] <= cases.load_case(case)["truncation_drift"]
        assert all(s.source for s in states)
    with pytest.raises(ValueError, match="declares no damage_states.*cases that do: column, frame"):
        study.damage_states("linear")


@pytest.fixture(scope="module")
def column(tmp_path_factory):
    """The column's smoke training (trained at 0.2 g on one column), its run id and store, and a
    folder of three synthetic .AT2 records."""
    from mcgru.training import train

    root = tmp_path_factory.mktemp("fragility")
    uri = f"sqlite:///{root}/mlflow.db"
    config = load_config("column", "mcgru", "smoke", [f"tracking.tracking_uri={uri}", f"data.data_dir={root / 'data'}"])
    run_id = train(config)["run_id"]
    records = root / "records"
    records.mkdir()
    rng = np.random.default_rng(1)
    for i in range(3):
        write_at2(records / f"r{i}.AT2", np.convolve(rng.standard_normal(1500), np.ones(5) / 5, "same")
                  * np.hanning(1500), 0.01, title=f"synthetic {i}")
    return run_id, uri, records


def read(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def fragility(column, out, *flags) -> list[str]:
    run_id, uri, records = column
    return ["fragility", run_id, "--tracking-uri", uri, "--records", str(records), "--out", str(out), *flags]


def test_check_runs_end_to_end_and_logs_a_run_tagged_with_the_model(column, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(fragility(column, out, "--test-structures", "--stripes", "0.1", "0.2", "0.4", "--check",
                          "--allow-extrapolation")) == 0
    rows = read(out / "fragility.csv")
    assert [r["state"] for r in rows] == ["IO", "LS", "CP", "collapse"]
    assert {r["structure"] for r in rows} == {"test/1"} and rows[0]["in_range"] == "False"  # reported apart
    for key in ("theta_surrogate", "beta_surrogate", "theta_simulator", "beta_simulator", "agreement",
                "seconds_surrogate", "seconds_simulator"):
        assert key in rows[0]
    assert float(rows[0]["seconds_simulator"]) > 0 and 0 <= float(rows[0]["agreement"]) <= 1
    stripes = read(out / "stripes.csv")
    assert len(stripes) == 4 * 3 and {r["analyses_simulator"] for r in stripes} == {"3"}
    assert (out / "fragility.png").stat().st_size > 10_000
    printed = capsys.readouterr()
    assert "beyond the training ranges (apart)" in printed.out and "simulator" in printed.out
    assert "simulating column fragility" in printed.err  # the progress of the simulator's analyses
    client = tracking.Store.of(column[1]).client()
    [run] = client.search_runs([client.get_experiment_by_name("fragility").experiment_id])
    assert run.data.tags[MODEL_RUN_TAG] == column[0] and run.info.status == "FINISHED"
    assert run.data.metrics["seconds_simulator"] > 0 and run.data.params["stripes_g"] == "0.1 0.2 0.4"
    assert {a.path for a in client.list_artifacts(run.info.run_id)} == {"fragility.csv", "stripes.csv",
                                                                          "fragility.png"}


def test_the_two_sides_agree_when_the_surrogate_gives_the_simulators_answers(column, tmp_path, monkeypatch):
    """The surrogate's peak drifts replaced by the simulator's own (one analysis each, shared):
    the same counts, the same fits, every analysis in the same state."""
    simulate, answers = study.simulator_peaks, {}

    def simulator(*args, **kwargs):
        if "peaks" not in answers:
            answers["peaks"] = simulate(*args, **kwargs)
        return answers["peaks"]

    def surrogate(predictor, structures, records, stripes, **_):
        peaks, _ = simulator(predictor.case, predictor.signature, [s.inputs for s in structures], records, stripes,
                             progress=False)
        return study.Peaks(peaks.drift, peaks.drift, peaks.drift, np.zeros_like(peaks.drift))

    monkeypatch.setattr(study, "simulator_peaks", simulator)
    monkeypatch.setattr(study, "surrogate_peaks", surrogate)
    out = tmp_path / "same"
    assert main(fragility(column, out, "--structure", "test/1", "--stripes", "0.1", "0.2", "0.3", "0.4", "--check",
                          "--allow-extrapolation")) == 0
    rows = read(out / "fragility.csv")
    assert any(r["theta_simulator"] for r in rows)  # some state is determined
    for row in rows:
        assert row["theta_surrogate"] == row["theta_simulator"] and row["beta_surrogate"] == row["beta_simulator"]
        assert row["theta_error"] in ("", "0") and row["beta_error"] in ("", "0") and row["agreement"] == "1"


def test_stripes_outside_the_trained_range_are_refused_in_one_line_before_any_analysis(column, tmp_path,
                                                                                        monkeypatch, capsys):
    def never(*args, **kwargs):
        raise AssertionError("no analysis may run")

    monkeypatch.setattr(study, "surrogate_peaks", never)
    monkeypatch.setattr(study, "simulator_peaks", never)
    assert main(fragility(column, tmp_path / "out", "--test-structures", "--stripes", "0.1", "0.2", "--check")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--stripes 0.1 g lie outside the trained PGA range [0.2, 0.2] g" in err and "--allow-extrapolation" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("flags, message", [
    (["--stripes", "0.2", "-1"], "--stripes -1.0 is not valid"),
    (["--test-structures", "--structure", "test/1"], "give the structures one way"),
    (["--structure", "test/9", "--stripes", "0.2", "0.3", "--allow-extrapolation"],
     "'test/9' is not a structure of the run's dataset"),
    (["--structure", "test/1"], "the model was trained at one PGA (0.2 g): give --stripes"),
    (["--records", "nowhere"], "neither a record set (farfield, nearfield"),
])
def test_bad_arguments_are_refused_in_one_line(column, tmp_path, capsys, flags, message):
    run_id, uri, _ = column
    argv = ["fragility", run_id, "--tracking-uri", uri, "--out", str(tmp_path / "out"), *flags]
    if "--structure" not in flags and "--test-structures" not in flags:
        argv.append("--test-structures")
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_one_stripe_gives_each_buildings_probabilities_and_the_throughput(column, tmp_path, capsys):
    buildings = tmp_path / "buildings.csv"
    buildings.write_text("height,axial_ratio\n1.6,0.38\n2.1,0.65\n1.2,0.2\n")
    out = tmp_path / "scenario"
    assert main(fragility(column, out, "--structures", str(buildings), "--stripes", "0.2",
                          "--allow-extrapolation")) == 0
    rows = read(out / "scenario.csv")
    assert [r["structure"] for r in rows] == ["row 1", "row 2", "row 3"] and rows[1]["height"] == "2.1"
    for row in rows:
        shares = [float(row[f"p_{s}"]) for s in ("IO", "LS", "CP", "collapse")]
        assert shares == sorted(shares, reverse=True)  # passing a state passes the ones below it
        states = [float(row[k]) for k in row if k.startswith("p_in_")]
        assert sum(states) == pytest.approx(1) and min(states) >= 0
    assert "structures/s" in capsys.readouterr().out
    assert not (out / "fragility.csv").exists()


def test_latest_run_finds_the_latest_finished_training(column):
    run_id, uri, _ = column
    assert latest_run("column", uri, preset="smoke") == run_id
    with pytest.raises(ValueError, match="no FINISHED paper-preset mcgru training of column"):
        latest_run("column", uri)


@pytest.mark.parametrize("states, message", [
    ([{"name": "a", "drift": 0.02, "source": "s"}, {"name": "b", "drift": 0.01, "source": "s"}], "must rise"),
    ([{"name": "a", "drift": 0.08, "source": "s"}], "in \\(0, truncation_drift = 0.05\\]"),
    ([{"name": "a", "drift": 0.01}], "exactly the keys name, drift, source"),
    ([{"name": "a", "drift": 0.01, "source": "s"}, {"name": "a", "drift": 0.02, "source": "s"}], "names a state twice"),
])
def test_a_cases_damage_states_are_validated_naming_the_file_and_key(states, message, tmp_path):
    from mcgru.data import cases

    with pytest.raises(ValueError, match=f"case.yaml: damage_states.*{message}"):
        cases._check_damage_states(tmp_path / "case.yaml", states, 0.05)


def test_a_model_trained_before_bands_is_calibrated_on_its_validation_structures_first(column, tmp_path, capsys):
    """A checkpoint without a calibration (an older training) still gets its band: calibrated
    on the run's validation structures, said in a warning, kept out of the surrogate's time."""
    import torch

    run_id, uri, records = column
    exported = tracking.Store.of(uri).checkpoint_dir / run_id / "best.pt"
    content = torch.load(exported, weights_only=True)
    assert content.pop("calibration") is not None
    older = tmp_path / "older.pt"
    torch.save(content, older)
    out = tmp_path / "out"
    assert main(["fragility", str(older), "--tracking-uri", uri, "--records", str(records), "--out", str(out),
                 "--test-structures", "--stripes", "0.1", "0.2", "0.4", "--allow-extrapolation"]) == 0
    assert "carries no calibrated band (trained before bands existed): calibrated on" in capsys.readouterr().err
    rows = read(out / "stripes.csv")
    assert all(0 <= float(r["probability_calibrated"]) <= 1 for r in rows)  # the calibration's probabilities
