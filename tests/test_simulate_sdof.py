"""Physics checks of the SDOF simulators against closed forms and an independent ODE solver."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.integrate import solve_ivp, trapezoid

from mcgru.simulate import bouc_wen, linear

DT = 0.02
STIFFEST = (80.0, 100e3)  # Table 2: m (kg), k (N/m), highest frequency 5.63 Hz
SOFTEST = (300.0, 20e3)  # Table 2: lowest frequency 1.30 Hz
SIMULATORS = [linear, bouc_wen]


@functools.cache
def farfield():
    """FEMA P695 far-field records at PGA 1 g: (ids, acceleration [44, 1500] m/s²)."""
    from mcgru.data.groundmotions import load_set

    prepared = load_set("farfield")
    return prepared.ids, prepared.acceleration


def record(record_id):
    ids, acceleration = farfield()
    return acceleration[ids.index(record_id)]


def ramp_response(t, omega, zeta):
    """Displacement and velocity of ẍ + 2ζωẋ + ω²x = −t·H(t) from rest (unit ground ramp)."""
    omega_d = omega * np.sqrt(1.0 - zeta**2)
    tau = np.maximum(t, 0.0)
    decay = np.exp(-zeta * omega * tau)
    a, b = 2.0 * zeta / omega**3, (2.0 * zeta**2 - 1.0) / (omega**2 * omega_d)
    cos, sin = np.cos(omega_d * tau), np.sin(omega_d * tau)
    x = tau / omega**2 - a + decay * (a * cos + b * sin)
    v = 1.0 / omega**2 + decay * ((-zeta * omega * a + omega_d * b) * cos
                                  - (zeta * omega * b + omega_d * a) * sin)
    return -x * (t > 0), -v * (t > 0)


def piecewise_linear_response(ag, dt, omega, zeta, t):
    """Exact response to ag linearly interpolated between samples: a sum of ground ramps."""
    slopes = np.diff(ag) / dt
    slope_changes = np.diff(np.concatenate([[0.0], slopes, [0.0]]))
    x, v = np.zeros_like(t), np.zeros_like(t)
    for j, change in enumerate(slope_changes):
        xr, vr = ramp_response(t - j * dt, omega, zeta)
        x += change * xr
        v += change * vr
    return x, v


def test_linear_is_exact_for_piecewise_linear_input():
    rng = np.random.default_rng(0)
    ag = rng.normal(size=(3, 250))
    ag[:, 0] = 0.0  # from rest, no step at t = 0
    mass = np.array([80.0, 150.0, 300.0])
    stiffness = np.array([100e3, 50e3, 20e3])
    zeta = np.array([0.05, 0.0, 0.3])
    x = linear.simulate(ag, DT, mass, stiffness, zeta)
    t = np.arange(ag.shape[1]) * DT
    for i in range(3):
        omega = np.sqrt(stiffness[i] / mass[i])
        reference, _ = piecewise_linear_response(ag[i], DT, omega, zeta[i], t)
        assert np.abs(x[i] - reference).max() <= 1e-9 * np.abs(reference).max()


def test_linear_free_vibration_after_a_pulse():
    """After a triangular pulse the response is the closed-form damped free vibration."""
    mass, stiffness, zeta, pulse = 150.0, 50e3, 0.05, 3.0
    omega = np.sqrt(stiffness / mass)
    omega_d = omega * np.sqrt(1 - zeta**2)
    ag = np.zeros(400)
    ag[1] = pulse  # ag rises to 3 m/s² at t = dt and is back to 0 at t = 2 dt
    x = linear.simulate(ag[None], DT, mass, stiffness, zeta)[0]

    t_end = 2 * DT
    x0, v0 = piecewise_linear_response(ag[:3], DT, omega, zeta, np.array([t_end]))
    tau = np.arange(ag.size) * DT - t_end
    free = np.exp(-zeta * omega * tau) * (
        x0 * np.cos(omega_d * tau) + (v0 + zeta * omega * x0) / omega_d * np.sin(omega_d * tau)
    )
    after = tau >= 0
    assert np.abs(x[after] - free[after]).max() <= 1e-6 * np.abs(free).max()


def test_linear_harmonic_steady_state_amplitude_and_phase():
    """Sampled sine below, at and above resonance: steady state of its piecewise-linear interpolant.

    Linear interpolation of samples at spacing h is the impulse train convolved with a triangle
    of width 2h, so the fundamental keeps its phase and gets the gain sinc²(Ωh/2) (≈ 1 − 1e-4
    here, large against the 1e-6 tolerance); the images near 2π/h stay below 1e-8.
    """
    h, mass, zeta = 1e-3, 100.0, 0.05
    omega = 2 * np.pi * 3.0
    ratios = np.array([0.5, 1.0, 2.0])
    big_omega = ratios * omega
    t = np.arange(22_000) * h
    ag = 2.0 * np.sin(big_omega[:, None] * t)
    x = linear.simulate(ag, h, mass, omega**2 * mass, zeta)

    fir_gain = np.sinc(big_omega * h / 2 / np.pi) ** 2  # np.sinc(u) = sin(πu)/(πu)
    amplitude = 2.0 * fir_gain / np.hypot(omega**2 - big_omega**2, 2 * zeta * omega * big_omega)
    phase = np.arctan2(2 * zeta * omega * big_omega, omega**2 - big_omega**2)
    tail = t >= 20.0  # transients have decayed by exp(-ζω·20 s) = 7e-9
    for i in range(3):
        basis = np.stack([np.sin(big_omega[i] * t[tail]), np.cos(big_omega[i] * t[tail])], axis=1)
        (s, c), *_ = np.linalg.lstsq(basis, -x[i, tail], rcond=None)  # x = −A sin(Ωt − φ)
        assert abs(np.hypot(s, c) / amplitude[i] - 1) <= 1e-6
        assert abs(np.arctan2(-c, s) - phase[i]) <= 1e-6


@pytest.mark.parametrize("simulator", SIMULATORS, ids=lambda s: s.__name__)
def test_batch_equals_one_by_one(simulator):
    ids, acceleration = farfield()
    ag = acceleration[:4, :500] * np.array([[0.2], [0.5], [1.0], [0.8]])
    mass = np.array([80.0, 300.0, 150.0, 80.0])
    stiffness = np.array([100e3, 20e3, 50e3, 100e3])
    zeta = np.array([0.05, 0.02, 0.05, 0.1])
    batch = simulator.simulate(ag, DT, mass, stiffness, zeta)
    assert batch.shape == ag.shape and batch.dtype == np.float64
    for i in range(4):
        single = simulator.simulate(ag[i : i + 1], DT, mass[i], stiffness[i], zeta[i])
        np.testing.assert_allclose(batch[i], single[0], rtol=0, atol=1e-14 * np.abs(single).max())


GOOD = dict(ground_acceleration=np.ones((2, 5)), dt=0.02, mass=[100.0, 200.0], stiffness=5e4)
BAD_INPUTS = [
    ("ground_acceleration", dict(ground_acceleration=np.array([[0.0, np.nan, 1.0]] * 2))),
    ("ground_acceleration", dict(ground_acceleration=np.ones(5))),
    ("dt", dict(dt=0.0)),
    ("dt", dict(dt=-0.02)),
    ("dt", dict(dt=float("nan"))),
    ("mass", dict(mass=[100.0, 0.0])),
    ("mass", dict(mass=[100.0, 200.0, 300.0])),
    ("stiffness", dict(stiffness=-5e4)),
    ("stiffness", dict(stiffness=[np.inf, 5e4])),
    ("damping_ratio", dict(damping_ratio=-0.01)),
    ("damping_ratio", dict(damping_ratio=[0.05, np.nan])),
]


@pytest.mark.parametrize("simulator", SIMULATORS, ids=lambda s: s.__name__)
@pytest.mark.parametrize(
    "name, change", BAD_INPUTS, ids=[f"{n}-{i}" for i, (n, _) in enumerate(BAD_INPUTS)]
)
def test_bad_input_names_the_argument(simulator, name, change):
    with pytest.raises(ValueError, match=name):
        simulator.simulate(**{**GOOD, **change})


@pytest.mark.parametrize(
    "name, change",
    [("n", dict(n=0.5)), ("alpha \\+ beta", dict(alpha=-2.0)), ("substeps", dict(substeps=0)),
     ("beta", dict(beta=np.nan))],
)
def test_bouc_wen_bad_hysteresis_parameters(name, change):
    with pytest.raises(ValueError, match=name):
        bouc_wen.simulate(**GOOD, **change)


def test_bouc_wen_is_linear_at_tiny_amplitude():
    """At 1e-4 g the |f|^n terms are ~1e-12 of k·x: the difference is the RK4 error (≈ 2e-6)."""
    ag = farfield()[1][:2] * 1e-4
    mass, stiffness = np.array([STIFFEST[0], SOFTEST[0]]), np.array([STIFFEST[1], SOFTEST[1]])
    x_bw = bouc_wen.simulate(ag, DT, mass, stiffness)
    x_lin = linear.simulate(ag, DT, mass, stiffness)
    assert np.all(np.abs(x_bw - x_lin).max(axis=1) <= 1e-5 * np.abs(x_lin).max(axis=1))


def solve_ivp_reference(ag, dt, mass, stiffness, zeta=0.05):
    """Eq. (11)-(12) with DOP853 at rtol 1e-10, written independently of the module."""
    t = np.arange(ag.size) * dt
    k_kn, c = stiffness / 1000.0, 2 * zeta * np.sqrt(stiffness * mass)

    def rhs(time, state):
        x, v, f = state.reshape(3, -1)
        a_g = np.interp(time, t, ag)
        f_rate = k_kn * v - np.abs(v) * f**3 - 2.0 * v * np.abs(f) ** 3  # α = 1, β = 2, n = 3
        return np.concatenate([v, -a_g - (c * v + 1000.0 * f) / mass, f_rate])

    sol = solve_ivp(rhs, (0.0, t[-1]), np.zeros(3 * mass.size), method="DOP853",
                    rtol=1e-10, atol=1e-13, t_eval=t, max_step=dt)
    assert sol.success
    return sol.y[: mass.size]


def test_bouc_wen_matches_solve_ivp_on_a_real_record():
    ag = record("farfield/14a")  # the record with the largest sub-step sensitivity, at 1.0 g
    mass, stiffness = np.array([STIFFEST[0], SOFTEST[0]]), np.array([STIFFEST[1], SOFTEST[1]])
    reference = solve_ivp_reference(ag, DT, mass, stiffness)
    x = bouc_wen.simulate(np.stack([ag, ag]), DT, mass, stiffness)
    error = np.abs(x - reference).max(axis=1) / np.abs(reference).max(axis=1)
    assert np.all(error <= 5e-3), error  # measured 8e-5 (stiffest), 1.2e-5 (softest)


def test_bouc_wen_halving_the_substep_changes_less_than_a_thousandth_of_peak():
    """All 44 far-field records at 1.0 g, stiffest and softest structure of Table 2."""
    acceleration = farfield()[1]
    ag = np.concatenate([acceleration, acceleration])
    n = acceleration.shape[0]
    mass = np.repeat([STIFFEST[0], SOFTEST[0]], n)
    stiffness = np.repeat([STIFFEST[1], SOFTEST[1]], n)
    x = bouc_wen.simulate(ag, DT, mass, stiffness)
    x_half = bouc_wen.simulate(ag, DT, mass, stiffness, substeps=2 * bouc_wen.DEFAULT_SUBSTEPS)
    change = np.abs(x - x_half).max(axis=1) / np.abs(x_half).max(axis=1)
    assert change.max() < 1e-3, change.max()  # measured 8.3e-5


def test_yielding_bouc_wen_keeps_a_residual_drift_and_dissipates_energy():
    """Softest structure at 1.0 g, then 20 s at rest: f stays below the yield asymptote
    f_y = (k_kN / (α + β))^(1/n), the oscillator comes to rest off its origin, and ∮ f dx > 0."""
    ag = np.concatenate([record("farfield/14a"), np.zeros(1000)])[None]
    mass, stiffness = SOFTEST
    x, force = bouc_wen.simulate(ag, DT, mass, stiffness, return_force=True)
    x, force = x[0], force[0]
    x_linear = linear.simulate(ag, DT, mass, stiffness)[0]

    yield_force = (stiffness / 1000.0 / 3.0) ** (1.0 / 3.0) * 1000.0  # N
    assert np.abs(force).max() <= yield_force
    assert np.abs(force).max() > 0.9 * yield_force  # it does yield
    peak = np.abs(x).max()
    assert np.abs(x[-1]) > 0.05 * peak  # residual drift
    assert np.abs(x[-50:] - x[-1]).max() < 1e-3 * peak  # at rest there
    assert np.abs(x_linear[-1]) < 1e-3 * np.abs(x_linear).max()  # the linear one returns home
    dissipated = trapezoid(force, x)  # ∫ f dx, J; the elastic energy left at f ≈ 0 is ~0
    assert np.abs(force[-1]) < 1e-3 * yield_force
    assert dissipated > 0.1 * yield_force * peak


@pytest.mark.parametrize("simulator", SIMULATORS, ids=lambda s: s.__name__)
def test_response_is_odd_in_the_ground_motion(simulator):
    """x(−ẍg) = −x(ẍg) from rest, even when yielding: the basis of training's `sign_flip`."""
    ids, acceleration = farfield()
    ag = acceleration[:2, :600]  # 1 g: the soft Bouc-Wen structure yields
    mass, stiffness = np.array([SOFTEST[0], STIFFEST[0]]), np.array([SOFTEST[1], STIFFEST[1]])
    forward, flipped = simulator.simulate(ag, DT, mass, stiffness), simulator.simulate(-ag, DT, mass, stiffness)
    np.testing.assert_allclose(flipped, -forward, rtol=0, atol=1e-12 * np.abs(forward).max())


@pytest.mark.parametrize("simulator", SIMULATORS, ids=lambda s: s.__name__)
def test_response_to_a_record_prefix_is_the_prefix_of_the_response(simulator):
    """Causality from rest: the first N steps of a response are the response to the first N steps
    of its record, the basis of training's `train_window`."""
    ids, acceleration = farfield()
    ag = acceleration[:2, :600]  # 1 g: the soft Bouc-Wen structure yields in these 12 s
    mass, stiffness = np.array([SOFTEST[0], STIFFEST[0]]), np.array([SOFTEST[1], STIFFEST[1]])
    full, prefix = simulator.simulate(ag, DT, mass, stiffness), simulator.simulate(ag[:, :250], DT, mass, stiffness)
    np.testing.assert_allclose(prefix, full[:, :250], rtol=0, atol=1e-12 * np.abs(full).max())
    assert np.abs(full[:, 250:]).max() > 0.1 * np.abs(full).max()  # the part left out matters
