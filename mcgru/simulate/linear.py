"""Linear SDOF oscillator, paper eq. (7): m ẍ + c ẋ + k x = −m ẍg, with c = 2ζ√(k m).

The ground acceleration is taken as piecewise linear between its samples (first-order hold),
and the state-space system ṡ = A s + b ẍg, s = [x, ẋ], is discretised exactly for that input
(the Nigam-Jennings recurrence):

    s_{k+1} = Φ s_k + B0 ẍg_k + B1 ẍg_{k+1},

with Φ, B0, B1 read off the matrix exponential of the augmented system per structure. There is
no period elongation or amplitude decay as in Newmark: the only error is floating-point
round-off. Zero initial conditions.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from mcgru.simulate import Feature, Input, Response, Simulator, in_batches
from mcgru.simulate._inputs import check_batch


def _first_order_hold_coefficients(omega: np.ndarray, zeta: np.ndarray, dt: float):
    """Exact recurrence coefficients for piecewise-linear input.

    Args:
        omega: [n] natural circular frequencies (rad/s).
        zeta: [n] damping ratios.
        dt: sample interval (s).

    Returns:
        phi [n, 2, 2], b0 [n, 2], b1 [n, 2] with s_{k+1} = phi s_k + b0 u_k + b1 u_{k+1}.
    """
    n = omega.shape[0]
    # Augmented state z = [x, ẋ, u, Δu] in scaled time τ = t/dt: u(τ) = u_k + Δu τ on [0, 1].
    augmented = np.zeros((n, 4, 4))
    augmented[:, 0, 1] = dt
    augmented[:, 1, 0] = -(omega**2) * dt
    augmented[:, 1, 1] = -2.0 * zeta * omega * dt
    augmented[:, 1, 2] = -dt  # ẍ gets −ẍg
    augmented[:, 2, 3] = 1.0
    transition = expm(augmented)  # [n, 4, 4]
    phi = transition[:, :2, :2]
    gamma_u = transition[:, :2, 2]  # response to a constant u_k over the step
    gamma_du = transition[:, :2, 3]  # response to the ramp Δu τ
    return phi, gamma_u - gamma_du, gamma_du


def simulate(ground_acceleration, dt, mass, stiffness, damping_ratio=0.05) -> np.ndarray:
    """Relative displacement of linear SDOF oscillators, one per ground-motion row.

    Args:
        ground_acceleration: [n, T] ground acceleration (m/s²), piecewise linear between samples.
        dt: sample interval (s).
        mass: [n] or scalar, kg (> 0).
        stiffness: [n] or scalar, N/m (> 0).
        damping_ratio: [n] or scalar ζ of critical damping (>= 0), default 0.05.

    Returns:
        displacement [n, T] (m) relative to the ground, starting at rest (x = ẋ = 0 at t = 0).
    """
    ag, dt, p = check_batch(
        ground_acceleration, dt, allow_zero=("damping_ratio",),
        mass=mass, stiffness=stiffness, damping_ratio=damping_ratio,
    )
    omega = np.sqrt(p["stiffness"] / p["mass"])
    # A batch holds few distinct structures (89 in the paper preset): one expm per structure.
    distinct, lane_to_distinct = np.unique(
        np.stack([omega, p["damping_ratio"]], axis=1), axis=0, return_inverse=True
    )
    coefficients = _first_order_hold_coefficients(distinct[:, 0], distinct[:, 1], dt)
    phi, b0, b1 = (c[lane_to_distinct.ravel()] for c in coefficients)
    p00, p01, p10, p11 = phi[:, 0, 0], phi[:, 0, 1], phi[:, 1, 0], phi[:, 1, 1]
    b0x, b0v, b1x, b1v = b0[:, 0], b0[:, 1], b1[:, 0], b1[:, 1]

    u = np.ascontiguousarray(ag.T)  # [T, n]: one contiguous row per time step
    forcing_x = b0x * u[:-1] + b1x * u[1:]  # [T-1, n], the input terms of the recurrence
    forcing_v = b0v * u[:-1] + b1v * u[1:]
    out = np.zeros_like(u)
    x = np.zeros(ag.shape[0])
    v = np.zeros(ag.shape[0])
    for k in range(u.shape[0] - 1):
        x, v = p00 * x + p01 * v + forcing_x[k], p10 * x + p11 * v + forcing_v[k]
        out[k + 1] = x
    return np.ascontiguousarray(out.T)


def simulate_iter(ground_acceleration, dt, mass, stiffness, **options):
    """`simulate` as the simulator contract's iterator of (row, displacement, status, reason)."""
    return in_batches(simulate, ground_acceleration, dt, {"mass": mass, "stiffness": stiffness}, options)


SDOF_INPUTS = (Input("mass", "kg"), Input("stiffness", "N/m"))
"""Per-structure inputs of the SDOF oscillators (columns of configs/structures/sdof.yaml), > 0."""

SDOF_FEATURES = (Feature("mass", "kg"), Feature("stiffness", "N/m"))
"""What the network is fed about an oscillator (eq. 4): its inputs, min-max scaled."""

SDOF_RESPONSES = (Response("displacement", "m"),)
"""The relative displacement of the mass."""


def sdof_features(mass, stiffness) -> np.ndarray:
    """The features of oscillators given by their mass [n] and stiffness [n]: [n, 2]."""
    return np.stack([np.asarray(mass, np.float64), np.asarray(stiffness, np.float64)], axis=-1).reshape(-1, 2)


SDOF_EXAMPLES = {"mass": (80.0, 300.0, 160.0, 220.0), "stiffness": (20e3, 100e3, 60e3, 90e3)}
"""Structures of Table 2's range (the validation / test structures of cases 1-2), for benchmarks."""

SIMULATOR = Simulator(
    name="linear", inputs=SDOF_INPUTS, features=SDOF_FEATURES, responses=SDOF_RESPONSES,
    simulate_iter=simulate_iter, derive=sdof_features,
    sources=("mcgru.simulate.linear", "mcgru.simulate._inputs"),
    examples=SDOF_EXAMPLES, example_pga_g=0.5, batched=True)
