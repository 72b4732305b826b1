"""Bouc-Wen hysteretic SDOF oscillator, paper eq. (11)-(12).

    m ẍ + c ẋ + 1000 f = −m ẍg                              (11), in N
    ḟ = k_kN ẋ − α |ẋ| |f|^(n−1) f − β ẋ |f|^n              (12), f in kN, k_kN = k / 1000 kN/m

with c = 2ζ√(k m) from the initial stiffness k (N/m), x in m, and α = 1, β = 2, n = 3 in the paper.

Units: the hysteresis law (12) is not dimensionless, so its units decide the yield force
f_y = (k_kN / (α + β))^(1/n). In kN with the paper's structures (k = 20-100 kN/m) that gives
f_y ≈ 1.9-3.2 kN against peak inertia forces m·PGA ≈ 0.2-2.9 kN at 0.2-1.0 g, so structures
yield at the larger PGAs and keep residual drifts (Section 3.2: "entering plastic stage with
residual deformations"). Read in newtons the same law gives f_y ≈ 19-32 N, reached at
0.006-0.04 g: every structure would yield under every record and drift away.

Integrator: classical fourth-order Runge-Kutta on the state (x, ẋ, f) with ``substeps`` fixed
sub-steps per sample interval dt, the ground acceleration interpolated linearly within the
interval (the same piecewise-linear input as `mcgru.simulate.linear`). The |ẋ| kink at every
velocity reversal lowers the observed order to ~1.5, so the default is chosen by measurement:
with 10 sub-steps of 2 ms at dt = 0.02 s, over all 44 FEMA P695 far-field records at PGA 1.0 g,
halving the sub-step changes the response of the stiffest (k = 100 kN/m, m = 80 kg) and the
softest (20 kN/m, 300 kg) structure of Table 2 by at most 8.3e-5 of its peak (5 sub-steps:
2.3e-4; 2 sub-steps: 2.4e-3), and the response differs from a DOP853 solution at rtol 1e-10 by
8e-5 (stiffest) and 1.2e-5 (softest) of its peak on record farfield/14a, the most sensitive one
(both checked in tests/test_simulate_sdof.py).
"""

from __future__ import annotations

import numpy as np

from mcgru.simulate import Simulator, in_batches
from mcgru.simulate._inputs import check_batch
from mcgru.simulate.linear import SDOF_EXAMPLES, SDOF_FEATURES, SDOF_INPUTS, SDOF_RESPONSES, sdof_features

KN = 1000.0
"""Newtons per kN: the restoring force f and the stiffness inside eq. (12) are in kN, kN/m."""

DEFAULT_SUBSTEPS = 10
"""RK4 sub-steps per sample interval (see the module docstring for how it was chosen)."""


def simulate(
    ground_acceleration,
    dt,
    mass,
    stiffness,
    damping_ratio=0.05,
    *,
    alpha: float = 1.0,
    beta: float = 2.0,
    n: float = 3.0,
    substeps: int = DEFAULT_SUBSTEPS,
    return_force: bool = False,
):
    """Relative displacement of Bouc-Wen SDOF oscillators, one per ground-motion row.

    Args:
        ground_acceleration: [n_s, T] ground acceleration (m/s²), piecewise linear in time.
        dt: sample interval (s).
        mass: [n_s] or scalar, kg (> 0).
        stiffness: [n_s] or scalar initial stiffness k, N/m (> 0).
        damping_ratio: [n_s] or scalar ζ (>= 0); c = 2ζ√(k m).
        alpha: α, hysteresis parameter of eq. (12) (f in kN); α + β > 0.
        beta: β, hysteresis parameter of eq. (12) (f in kN); α + β > 0.
        n: n, the exponent of eq. (12) (f in kN); n >= 1.
        substeps: RK4 sub-steps per dt (>= 1).
        return_force: also return the restoring force.

    Returns:
        displacement [n_s, T] (m), starting at rest; with ``return_force`` the tuple
        (displacement, restoring force [n_s, T] in N).
    """
    ag, dt, p = check_batch(
        ground_acceleration, dt, allow_zero=("damping_ratio",),
        mass=mass, stiffness=stiffness, damping_ratio=damping_ratio,
    )
    for name, value in (("alpha", alpha), ("beta", beta), ("n", n)):
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n!r}")
    if alpha + beta <= 0:
        raise ValueError(f"alpha + beta must be > 0 (a finite yield force), got {alpha + beta!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")

    m, k = p["mass"], p["stiffness"]
    k_kn = k / KN
    damping_per_mass = 2.0 * p["damping_ratio"] * np.sqrt(k / m)  # c / m
    force_per_mass = KN / m  # converts f (kN) to an acceleration (m/s²)

    def derivatives(v, f, ag_now):
        abs_f = np.abs(f)
        accel = -ag_now - damping_per_mass * v - force_per_mass * f
        f_rate = k_kn * v - abs_f ** (n - 1) * (alpha * np.abs(v) * f + beta * v * abs_f)
        return accel, f_rate

    h = dt / substeps
    u = np.ascontiguousarray(ag.T)  # [T, n_s]: one contiguous row per time step
    x_out = np.zeros_like(u)
    f_out = np.zeros_like(u)
    x = np.zeros(u.shape[1])
    v = np.zeros_like(x)
    f = np.zeros_like(x)
    for step in range(u.shape[0] - 1):
        u0, du = u[step], u[step + 1] - u[step]
        for j in range(substeps):
            ag_start = u0 + du * (j / substeps)
            ag_mid = u0 + du * ((j + 0.5) / substeps)
            ag_end = u0 + du * ((j + 1) / substeps)
            a1, g1 = derivatives(v, f, ag_start)
            v1 = v + 0.5 * h * a1
            a2, g2 = derivatives(v1, f + 0.5 * h * g1, ag_mid)
            v2 = v + 0.5 * h * a2
            a3, g3 = derivatives(v2, f + 0.5 * h * g2, ag_mid)
            v3 = v + h * a3
            a4, g4 = derivatives(v3, f + h * g3, ag_end)
            x = x + (h / 6.0) * (v + 2.0 * v1 + 2.0 * v2 + v3)
            v = v + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            f = f + (h / 6.0) * (g1 + 2.0 * g2 + 2.0 * g3 + g4)
        x_out[step + 1] = x
        f_out[step + 1] = f
    displacement = np.ascontiguousarray(x_out.T)
    if return_force:
        return displacement, np.ascontiguousarray(f_out.T) * KN
    return displacement


def simulate_iter(ground_acceleration, dt, mass, stiffness, **options):
    """`simulate` as the simulator contract's iterator of (row, displacement, status, reason)."""
    return in_batches(simulate, ground_acceleration, dt, {"mass": mass, "stiffness": stiffness}, options)


SIMULATOR = Simulator(
    name="bouc_wen", inputs=SDOF_INPUTS, features=SDOF_FEATURES, responses=SDOF_RESPONSES,
    simulate_iter=simulate_iter, derive=sdof_features,
    sources=("mcgru.simulate.bouc_wen", "mcgru.simulate._inputs"),
    examples=SDOF_EXAMPLES, example_pga_g=0.5, batched=True)
