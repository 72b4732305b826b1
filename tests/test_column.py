"""Case 3 RC column (OpenSees): model build, properties vs Tables 8-10, linear limit, yielding,
statuses of failed / collapsed / timed-out analyses, CLI."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import butter, sosfiltfilt

from mcgru.cli import main
from mcgru.cli.column import load_columns
from mcgru.simulate import _column_model as cm
from mcgru.simulate import column, linear
from mcgru.units import G

DT = 0.02


def _noise_record(n_steps: int, pga_g: float, seed: int = 0) -> np.ndarray:
    """Band-limited (0.5-8 Hz) Gaussian noise with a 1 s ramp, scaled to ``pga_g`` (m/s²)."""
    rng = np.random.default_rng(seed)
    sos = butter(4, [0.5, 8.0], btype="band", fs=1 / DT, output="sos")
    a = sosfiltfilt(sos, rng.standard_normal(n_steps))
    a *= np.minimum(1.0, np.arange(n_steps) * DT)
    a[0] = 0.0
    return a * pga_g * G / np.abs(a).max()


def _pulse_record(n_steps: int, pga_g: float, period_s: float = 0.6) -> np.ndarray:
    """One full sine acceleration pulse then rest, peak ``pga_g`` (m/s²)."""
    t = np.arange(n_steps) * DT
    return np.where(t < period_s, np.sin(2 * np.pi * t / period_s), 0.0) * pga_g * G


def _nrmse(y, reference) -> float:
    return float(np.sqrt(np.mean((y - reference) ** 2) / np.mean(reference**2)))


@pytest.fixture(scope="module")
def batch():
    """Three analyses in one worker pool: low-PGA column, strong pulse, absurd 50 g pulse."""
    records = np.stack([
        _noise_record(500, 0.005),   # test column 4 (2.1 m, n = 0.1): stays elastic
        _pulse_record(500, 0.2),     # test column 1 (1.6 m, n = 0.38): yields (~3 % drift)
        _pulse_record(500, 50.0),    # test column 1: collapses
    ])
    heights, ratios = np.array([2.1, 1.6, 1.6]), np.array([0.1, 0.38, 0.38])
    return records, heights, ratios, column.simulate(records, DT, heights, ratios, workers=2)


def test_model_builds_and_matches_transformed_section_stiffness():
    """Low axial load: k ≈ 3 Ec I_tr / H³ - P / H (uncracked transformed section, P-Delta)."""
    s = cm.SECTION
    height, ratio = 2.0, 0.1
    mass, stiffness, frequency = column.properties(height, ratio)
    p = ratio * s.fc * s.gross_area
    assert mass == pytest.approx(p / G, rel=1e-12)
    ec = s.concrete_modulus
    n_modular = s.steel_modulus / ec
    y_outer = s.depth / 2 - s.cover - s.hoop_diameter - s.bar_diameter / 2
    bars_second_moment = s.bar_area * (8 * y_outer**2 + 4 * (y_outer / 3) ** 2)
    i_transformed = s.width * s.depth**3 / 12 + (n_modular - 1) * bars_second_moment
    analytic = 3 * ec * i_transformed / height**3 - p / height
    # Popovics tangent at 10 % of f'c is a few % below Ec.
    assert stiffness == pytest.approx(analytic, rel=0.05)
    assert stiffness < analytic
    assert frequency == pytest.approx(math.sqrt(stiffness / mass) / (2 * math.pi), rel=1e-12)
    fcc, eps_cc, eps_cu = cm.mander_confined(s)
    assert 1.2 * s.fc < fcc < 1.8 * s.fc and eps_cc > s.eps_c0 and eps_cu > 0.01


@pytest.mark.parametrize("split,index", [("test", 1), ("train", 25)])
def test_properties_match_paper_tables(split, index):
    row = next(c for c in load_columns()[split] if c["index"] == index)
    mass, stiffness, frequency = column.properties(row["height_m"], row["axial_ratio"])
    assert mass == pytest.approx(row["paper_mass_kg"], rel=0.01)
    assert stiffness == pytest.approx(row["paper_stiffness_N_per_m"], rel=0.15)
    assert frequency == pytest.approx(row["paper_frequency_Hz"], rel=0.15)


def test_low_pga_matches_linear_sdof(batch):
    """0.005 g on the lightly loaded column against m x'' + c x' + k x = -m a_g with the model's
    own m, k (properties) and ζ = 5 %: normalised RMS error below 10 %, peak within 5 %."""
    records, heights, ratios, result = batch
    assert result.status[0] == "ok", result.reason[0]
    mass, stiffness, _ = column.properties(heights[0], ratios[0])
    reference = linear.simulate(records[:1], DT, mass, stiffness, 0.05)[0]
    x = result.displacement[0]
    assert x[0] == 0.0
    assert _nrmse(x, reference) < 0.10
    assert np.abs(x).max() == pytest.approx(np.abs(reference).max(), rel=0.05)


def test_strong_pulse_yields_and_leaves_residual_drift(batch):
    records, heights, ratios, result = batch
    assert result.status[1] == "ok", result.reason[1]
    x = result.displacement[1]
    mass, stiffness, _ = column.properties(heights[1], ratios[1])
    elastic = linear.simulate(records[1:2], DT, mass, stiffness, 0.05)[0]
    # 10 s after a 0.6 s pulse the linear system is at rest; the column keeps a permanent offset.
    assert abs(elastic[-1]) < 1e-4
    residual_drift = abs(np.mean(x[-50:])) / heights[1]
    assert residual_drift > 0.002
    assert np.ptp(x[-50:]) < 0.1 * abs(np.mean(x[-50:]))  # at rest, not still swinging


def test_absurd_record_is_reported_collapsed_with_its_history_up_to_the_collapse(batch):
    _, heights, _, result = batch
    assert result.status[2] == "collapsed"
    assert "collapse limit" in result.reason[2]
    x = result.displacement[2]
    k = int(np.argmax(~np.isfinite(x)))  # first NaN: everything from there is NaN
    assert 1 < k and np.isnan(x[k:]).all() and np.isfinite(x[:k]).all()
    assert abs(x[k - 1]) > column.COLLAPSE_DRIFT * heights[2] >= np.abs(x[:k - 1]).max()
    assert result.ok.tolist() == [True, True, False]


def test_planted_nonconvergent_and_timeout_cases_are_reported():
    records = np.stack([_pulse_record(50, 0.3), _pulse_record(50, 0.3)])
    failed = column.simulate(records, DT, 1.6, 0.38, workers=2, tolerance=1e-300)
    assert failed.status.tolist() == ["failed", "failed"]
    assert all("retry ladder" in r for r in failed.reason)
    assert np.isnan(failed.displacement).all()
    timed_out = column.simulate(records[:1], DT, 1.6, 0.38, workers=1, time_limit_s=0.0)
    assert timed_out.status.tolist() == ["timeout"] and "wall-clock" in timed_out.reason[0]


def test_retry_ladder_rescues_steps_and_says_so():
    """A tolerance the regular Newton step cannot meet (1e-24 m) sends every step down the ladder;
    the analysis still ends ok, reports the rescue, and agrees with the regular solution."""
    ops = cm.import_opensees()
    record = _pulse_record(30, 0.3)
    options = dict(time_limit_s=60.0, collapse_drift=0.1)
    regular, status, reason = cm.transient(ops, record, DT, 1.6, 0.38, **options)
    assert (status, reason) == ("ok", "")
    rescued, status, reason = cm.transient(ops, record, DT, 1.6, 0.38, tolerance=1e-24, **options)
    assert status == "ok" and reason.startswith("retry ladder rescued")
    np.testing.assert_allclose(rescued, regular, atol=0.01 * np.abs(regular).max())


def test_simulate_iter_yields_each_row_once_with_index():
    records = np.stack([_noise_record(60, 0.01, seed) for seed in range(3)])
    seen = sorted(i for i, x, status, _ in column.simulate_iter(records, DT, [1.0, 1.5, 2.0], 0.3,
                                                                workers=2) if status == "ok")
    assert seen == [0, 1, 2]


@pytest.mark.parametrize("kwargs,match", [
    (dict(axial_ratio=1.2), "axial_ratio"),
    (dict(height=[1.6, 1.6]), "height"),
    (dict(tolerance=0.0), "tolerance"),
    (dict(collapse_drift=-1.0), "collapse_drift"),
    (dict(workers=0), "workers"),
])
def test_bad_input_raises_before_any_analysis(kwargs, match):
    args = dict(ground_acceleration=np.zeros((1, 10)), dt=DT, height=1.6, axial_ratio=0.38)
    with pytest.raises(ValueError, match=match):
        column.simulate_iter(**{**args, **kwargs})


def test_cli_pushover_plot_shows_hysteresis(tmp_path):
    drift, shear = column.cyclic_pushover(1.6, 0.38, drift_amplitudes=(0.005, 0.02), cycles=1)
    # Backbone: yields between 100 and 300 kN; cycles dissipate energy (loop area > 0).
    assert 100e3 < shear.max() < 300e3 and 100e3 < -shear.min() < 300e3
    dissipated = np.sum(0.5 * (shear[1:] + shear[:-1]) * np.diff(drift)) * 1.6
    assert dissipated > 0.2 * shear.max() * 0.02 * 1.6
    out = tmp_path / "pushover.png"
    assert main(["column", "pushover", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_cli_properties_table_lists_all_38_columns(capsys):
    assert main(["column", "properties"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| train")
             or line.startswith("| val") or line.startswith("| test")]
    assert len(lines) == 38


def test_worker_killed_mid_run_is_reported_and_pool_recreated():
    """SIGKILL one worker after the first result: the pool dies, a fresh one reruns what was
    unfinished (a row running at a single break is retried), every row comes back once, ok."""
    import multiprocessing
    import os
    import signal

    records = np.stack([_noise_record(1500, 0.05, seed) for seed in range(6)])
    results = {}
    for index, x, status, reason in column.simulate_iter(records, DT, 1.6, 0.38, workers=2):
        if not results:
            os.kill(multiprocessing.active_children()[0].pid, signal.SIGKILL)
        results[index] = (status, reason)
    assert sorted(results) == list(range(6))
    assert all(status == "ok" for status, _ in results.values())


def test_unguarded_script_gets_a_clear_error_not_a_hang(tmp_path):
    """Spawned workers re-import the caller's script; without a __main__ guard they die at
    start. simulate must say so instead of recreating the pool forever."""
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text(
        "import numpy as np\n"
        "from mcgru.simulate import column\n"
        "column.simulate(np.zeros((1, 3)), 0.02, 1.6, 0.38, workers=1)\n"
    )
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert run.returncode != 0
    assert "__main__" in run.stderr and "guard" in run.stderr


def test_yielding_response_is_odd_in_the_ground_motion():
    """The section is symmetric: x(−ẍg) = −x(ẍg) from rest, the basis of training's `sign_flip`."""
    pulse = _pulse_record(300, 0.2)  # yields test column 1 (~3 % drift)
    result = column.simulate(np.stack([pulse, -pulse]), DT, 1.6, 0.38, workers=1, progress=False)
    assert list(result.status) == ["ok", "ok"]
    forward, flipped = result.displacement
    assert np.abs(forward).max() / 1.6 > 0.01  # beyond yield
    np.testing.assert_allclose(flipped, -forward, rtol=0, atol=1e-6 * np.abs(forward).max())
