"""Calibrated bands (mcgru.evaluation.intervals) on a case with a known answer: the linear SDOF,
whose exact response the Nigam-Jennings recurrence gives. A mis-tuned oscillator (stiffness and
damping off by a random amount per structure) plays a surrogate with errors; the band calibrated
on its validation structures must cover the test structures' exact responses at its nominal
level, within the sampling error of the test set's size."""

import numpy as np
import pytest

from mcgru.data import cases
from mcgru.evaluation import Evaluation
from mcgru.evaluation.intervals import calibrate, check_level, conformal_rank, suffix
from mcgru.simulate import linear

DT, STEPS, RECORDS = 0.02, 400, 8


def records(rng, n):
    """[n, STEPS] enveloped white noise (m/s²), peak 1 g before scaling."""
    time = np.arange(STEPS) * DT
    noise = rng.standard_normal((n, STEPS)) * (time / 2) * np.exp(1 - time / 2)
    return noise / np.abs(noise).max(axis=1, keepdims=True) * 9.81


def evaluation(rng, n_structures, ground):
    """An `Evaluation` of n_structures random oscillators x the records: exact target, a mis-tuned
    oscillator's prediction, features as min-max scaled inputs."""
    mass = rng.uniform(80, 300, n_structures)
    stiffness = rng.uniform(20e3, 100e3, n_structures)
    pga = rng.choice([0.1, 0.3, 0.5], size=(n_structures, len(ground)))
    g = (ground[None] * pga[..., None]).reshape(-1, STEPS)
    m, k = np.repeat(mass, len(ground)), np.repeat(stiffness, len(ground))
    error = np.repeat(rng.normal(0, 0.08, n_structures), len(ground))
    target = linear.simulate(g, DT, m, k)[..., None]
    prediction = linear.simulate(g, DT, m, k * (1 + error), damping_ratio=0.05 * (1 + error))[..., None]
    features = np.stack([(m - 80) / 110 - 1, (k - 20e3) / 40e3 - 1], axis=1)
    n = len(g)
    return Evaluation(metrics={}, prediction=prediction, target=target, valid_steps=np.full(n, STEPS),
                      drift_length=np.zeros((n, 0)), truncation_drift=np.full(n, np.inf), status=np.zeros(n, int),
                      ci=np.zeros(n), structure_id=np.repeat(np.arange(n_structures), len(ground)),
                      record_id=np.tile(np.arange(len(ground)), n_structures), pga=pga.ravel(), features=features,
                      signature=cases.signature("linear"))


@pytest.mark.parametrize("method", ["scaled", "split"])
@pytest.mark.parametrize("level", [0.9, 0.8])
def test_a_band_calibrated_on_validation_covers_the_exact_linear_response_at_its_level(method, level):
    rng = np.random.default_rng(7)
    ground = records(rng, RECORDS)
    train_points = np.stack([rng.uniform(-1, 1, 30), rng.uniform(-1, 1, 30)], axis=1)
    validation, test = evaluation(rng, 40, ground), evaluation(rng, 40, ground)
    calibration = calibrate(validation, train_points, [0.1, 0.5], dt=DT, method=method, level=level)
    scores = test.calibrate(calibration, "test")
    tag = suffix(level)
    n_val, n_test = len(validation.pga), len(test.pga)
    # peaks: one Bernoulli trial per sample, and the calibration's own ±1/n_val
    peak_error = 3 * np.sqrt(level * (1 - level) * (1 / n_test + 1 / n_val))
    assert abs(scores[f"test/peak_coverage_{tag}"] - level) <= peak_error
    # steps: correlated within a sample; the spread of the samples' own coverage bounds the mean's
    inside = ((test.lower <= test.target) & (test.target <= test.upper)).mean(axis=(1, 2))
    step_error = 3 * np.sqrt(inside.var() / n_test + level * (1 - level) / n_val)
    assert abs(scores[f"test/coverage_{tag}"] - level) <= step_error
    assert scores[f"test/width_{tag}"] > 0
    assert np.all(test.lower <= test.prediction) and np.all(test.prediction <= test.upper)


def test_the_scaled_band_follows_the_response_and_the_split_band_does_not():
    rng = np.random.default_rng(3)
    ground = records(rng, RECORDS)
    validation, test = evaluation(rng, 30, ground), evaluation(rng, 30, ground)
    points = np.zeros((1, 2))
    widths = {}
    for method in ("scaled", "split"):
        test.calibrate(calibrate(validation, points, [0.1, 0.5], dt=DT, method=method), "test")
        widths[method] = (test.upper - test.lower)[..., 0]
    quiet = np.abs(test.prediction[..., 0]) < 0.1 * np.abs(test.prediction).max()
    assert np.ptp(widths["split"]) == pytest.approx(0, abs=1e-12) or np.allclose(
        widths["split"], widths["split"][:, :1])  # one width per sample (its out-of-range widening)
    assert widths["scaled"][quiet].mean() < widths["scaled"][~quiet].mean()


def test_the_band_widens_with_the_out_of_range_score():
    rng = np.random.default_rng(5)
    ground = records(rng, 4)
    validation = evaluation(rng, 20, ground)
    calibration = calibrate(validation, np.stack([rng.uniform(-1, 1, 20), rng.uniform(-1, 1, 20)], 1), [0.1, 0.5],
                            dt=DT)
    inside, far = calibration.novelty(np.array([[0.0, 0.0], [4.0, 4.0]]), np.array([0.3, 0.3]))
    assert far > 5 * max(inside, 1)
    beyond_pga = calibration.novelty(np.array([[0.0, 0.0]]), np.array([0.9]))[0]
    assert beyond_pga > inside  # a PGA 1 span past the training PGAs counts as distance 1
    prediction = np.ones((2, 10, 1))
    lower, upper = calibration.band(prediction, np.array([inside, far]))
    assert (upper - lower)[1].mean() == pytest.approx((upper - lower)[0].mean() * far / max(inside, 1))


def test_the_out_of_range_score_counts_the_simulators_inputs_where_they_are_known():
    rng = np.random.default_rng(2)
    validation = evaluation(rng, 10, records(rng, 2))
    features = np.stack([np.linspace(-1, 1, 5), np.zeros(5)], 1)
    inputs = np.stack([np.linspace(1.0, 2.0, 5), np.full(5, 0.4)], 1)  # e.g. height (m), axial ratio
    validation.inputs = np.tile([1.5, 0.4], (len(validation.pga), 1))
    calibration = calibrate(validation, features, [0.1, 0.5], dt=DT, train_inputs=inputs)
    assert calibration.input_ranges == [[1.0, 2.0], [0.4, 0.4]]
    same = calibration.novelty(features[:1], np.array([0.3]), inputs[:1])[0]
    taller = calibration.novelty(features[:1], np.array([0.3]), np.array([[3.0, 0.4]]))[0]
    unknown = calibration.novelty(features[:1], np.array([0.3]), np.array([[np.nan, np.nan]]))[0]
    assert same == unknown == 0
    # height 3 m scales to 3 on [-1, 1] over 1-2 m: nearest is the 2 m structure (feature 1 apart by 2,
    # input by 2), over the training structures' spacing (0.5 in each)
    assert calibration.reference == pytest.approx(np.hypot(0.5, 0.5))
    assert taller == pytest.approx(np.hypot(2, 2) / np.hypot(0.5, 0.5))


@pytest.mark.parametrize("level", [0, 1, 1.5, -0.1, True, "0.9"])
def test_a_level_outside_zero_one_is_refused_in_one_line(level):
    with pytest.raises(ValueError, match=r"lies in \(0, 1\)") as err:
        check_level(level)
    assert "\n" not in str(err.value)


def test_the_conformal_rank_and_the_metric_suffix():
    assert conformal_rank(9, 0.9) == 1.0  # ⌈10 * 0.9⌉ = 9 of 9: the largest
    assert conformal_rank(99, 0.9) == pytest.approx(90 / 99)
    assert (suffix(0.9), suffix(0.95), suffix(0.975)) == ("90", "95", "97.5")


def test_a_case_of_several_responses_gets_a_band_on_each_and_on_its_peak_drift():
    """The frame's three floors (floor_k = k x the oscillator's displacement here): each response
    and each peak its own band, scored per response, and the peak drift's band."""
    rng = np.random.default_rng(11)
    ground = records(rng, 4)

    def three_floors(one):
        n = len(one.pga)
        frame = cases.signature("frame")
        return Evaluation(**{**{f: getattr(one, f) for f in ("metrics", "valid_steps", "truncation_drift", "status",
                                                              "ci", "structure_id", "record_id", "pga", "features")},
                             "prediction": one.prediction * [1, 2, 3], "target": one.target * [1, 2, 3],
                             "drift_length": np.full((n, len(frame.drifts)), 3.0), "signature": frame})

    validation, test = three_floors(evaluation(rng, 20, ground)), three_floors(evaluation(rng, 20, ground))
    calibration = calibrate(validation, np.zeros((1, 2)), [0.1, 0.5], dt=DT)
    scores = test.calibrate(calibration, "test")
    assert test.lower.shape == test.upper.shape == test.prediction.shape
    for floor in ("floor_1", "floor_2", "floor_3"):
        assert 0.7 <= scores[f"test/{floor}/coverage_90"] <= 1 and 0.7 <= scores[f"test/{floor}/peak_coverage_90"] <= 1
    assert scores["test/floor_3/width_90"] == pytest.approx(3 * scores["test/floor_1/width_90"], rel=1e-6)
    low, high = calibration.peak_band(np.abs(test.prediction).max(axis=1), test.novelty)
    assert low.shape == high.shape == (len(test.pga), 3)
    assert 0.7 <= scores["test/drift_coverage_90"] <= 1
