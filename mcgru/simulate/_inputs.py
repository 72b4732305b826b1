"""Input validation shared by every simulator (`linear`, `bouc_wen`, `column`).

All checks run before any numerical work, and every `ValueError` names the argument at fault.
"""

from __future__ import annotations

import numpy as np


def check_batch(
    ground_acceleration, dt, *, allow_zero: tuple[str, ...] = (), **per_structure
) -> tuple[np.ndarray, float, dict[str, np.ndarray]]:
    """Validate one batch of (structure, record) pairs and bring it to float64.

    Args:
        ground_acceleration: [n, T] ground accelerations (m/s²), finite, n >= 1, T >= 1.
        dt: time step (s), finite and > 0.
        allow_zero: names among ``per_structure`` that may be 0 (e.g. ``"damping_ratio"``);
            all others must be > 0.
        **per_structure: per-structure parameters, each a scalar (broadcast to [n]) or [n].

    Returns:
        (ground_acceleration float64 [n, T], dt float, {name: float64 [n]}).

    Raises:
        ValueError: naming the argument that is NaN/inf, non-positive (negative for names in
            ``allow_zero``), of the wrong shape, or whose length differs from n.
    """
    ag = np.asarray(ground_acceleration, dtype=np.float64)
    if ag.ndim != 2 or ag.shape[0] == 0 or ag.shape[1] == 0:
        raise ValueError(
            f"ground_acceleration must have shape [n, T] with n, T >= 1, got shape {ag.shape}"
        )
    if not np.all(np.isfinite(ag)):
        raise ValueError("ground_acceleration contains NaN or inf")
    dt_arr = np.asarray(dt, dtype=np.float64)
    if dt_arr.ndim != 0 or not np.isfinite(dt_arr) or dt_arr <= 0:
        raise ValueError(f"dt must be a finite scalar > 0 (seconds), got {dt!r}")
    unknown = set(allow_zero) - set(per_structure)
    if unknown:
        raise ValueError(f"allow_zero names {sorted(unknown)}, valid: {sorted(per_structure)}")

    n = ag.shape[0]
    checked = {}
    for name, value in per_structure.items():
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim == 0:
            arr = np.full(n, float(arr))
        elif arr.ndim != 1 or arr.shape[0] != n:
            raise ValueError(
                f"{name} must be a scalar or have shape [{n}] (one per ground_acceleration row), "
                f"got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or inf")
        if name in allow_zero:
            if np.any(arr < 0):
                raise ValueError(f"{name} must be >= 0, got min {arr.min()!r}")
        elif np.any(arr <= 0):
            raise ValueError(f"{name} must be > 0, got min {arr.min()!r}")
        checked[name] = arr
    return ag, float(dt_arr), checked


def check_analysis_options(time_limit_s, collapse_drift, tolerance, workers) -> dict[str, float]:
    """The options of the OpenSees simulators' analyses, checked (ValueError naming the option):
    {time_limit_s (s, >= 0), collapse_drift (drift ratio, > 0), tolerance (m, > 0)} as floats;
    ``workers`` must be None (every core this process may use) or an integer >= 1."""
    if not (time_limit_s >= 0):
        raise ValueError(f"time_limit_s must be >= 0 (s), got {time_limit_s!r}")
    if not (collapse_drift > 0):
        raise ValueError(f"collapse_drift must be > 0 (drift ratio, e.g. 0.10), got {collapse_drift!r}")
    if not (tolerance > 0):
        raise ValueError(f"tolerance must be > 0 (m), got {tolerance!r}")
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ValueError(f"workers must be None (every core this process may use) or an integer >= 1, got {workers!r}")
    return dict(time_limit_s=float(time_limit_s), collapse_drift=float(collapse_drift), tolerance=float(tolerance))
