"""The OpenSees driver shared by the RC column (`mcgru.simulate._column_model`) and the RC frame
(`mcgru.simulate._frame_model`): importing OpenSees (`import_opensees`), the retry ladder
(`RETRY_LADDER`) and the transient analysis with its collapse checks and wall-clock limit
(`transient`). What differs between the models (how they are built and damped, what is read
after each record step, what counts as collapse) comes in as parameters.

Everything here runs inside one process's global OpenSees domain: call it from a worker process,
never from two threads. OpenSees is imported lazily by `import_opensees`, so importing this
module loads nothing.
"""

from __future__ import annotations

import atexit
import ctypes
import dataclasses
import functools
import importlib.util
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


@functools.cache
def import_opensees():
    """Return ``openseespy.opensees``, working around the Linux wheel's library lookup.

    The ``openseespylinux`` wheel bundles ``liblapack.so.3`` next to ``libblas.so.3`` but the
    former cannot find the latter, so the plain import fails with "Failed to import openseespy".
    Loading the bundled BLAS globally first lets the dynamic linker resolve it; nothing for the
    user to set. On other platforms (no ``openseespylinux``) this is a plain import.
    The process's exit is silenced too (`_silence_exit_message`).
    """
    spec = importlib.util.find_spec("openseespylinux")
    if spec is not None and spec.submodule_search_locations:
        blas = Path(next(iter(spec.submodule_search_locations))) / "lib" / "libblas.so.3"
        if blas.exists():
            ctypes.CDLL(str(blas), mode=ctypes.RTLD_GLOBAL)
    import openseespy.opensees as ops

    atexit.register(_silence_exit_message)
    return ops


def _silence_exit_message() -> None:
    """OpenSees writes "Process 0 Terminating" to stderr (C level) as a process that loaded it
    exits, after Python's exit handlers, one line per worker process and one for the parent of a
    column dataset: point this process's stderr (fd 2) at /dev/null once what Python wrote is
    flushed. Run at exit (`atexit`, before the handlers registered before OpenSees was loaded,
    which write nothing in mcgru's processes)."""
    sys.stderr.flush()
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)


@dataclasses.dataclass(frozen=True)
class Rung:
    """One rung of the retry ladder: sub-steps per record step, algorithm, test."""

    substeps: int
    algorithm: tuple
    test: str
    tolerance_factor: float
    max_iterations: int


RETRY_LADDER = (
    Rung(1, ("Newton",), "NormDispIncr", 1.0, 20),  # the regular step
    Rung(2, ("Newton",), "NormDispIncr", 1.0, 50),
    Rung(4, ("NewtonLineSearch", "-type", "Bisection"), "NormDispIncr", 1.0, 50),
    Rung(8, ("KrylovNewton",), "NormDispIncr", 1.0, 100),
    Rung(16, ("ModifiedNewton", "-initial"), "NormDispIncr", 10.0, 200),
    Rung(32, ("Newton",), "EnergyIncr", 1.0, 100),
)
"""Tried in order on a record step that failed, from where the failed attempt stopped; the next
record step starts again from the first rung. A rung integrates in steps of
dt / (``substeps`` of `transient` · the rung's ``substeps``) (the excitation is interpolated
linearly); ``tolerance_factor`` scales the tolerance (EnergyIncr reads the same number in N·m)."""


def _set_rung(ops, rung: Rung, tolerance: float) -> None:
    """Set the rung's algorithm and convergence test (``tolerance`` m, scaled by the rung)."""
    ops.algorithm(*rung.algorithm)
    ops.test(rung.test, tolerance * rung.tolerance_factor, rung.max_iterations)


def _advance_to(ops, t_target: float, substeps: int, dt: float, deadline: float) -> bool:
    """Integrate from the current (committed) time to ``t_target`` (s) in steps of about dt/substeps;
    False when a step fails or the clock passes ``deadline`` (`time.monotonic`, s) first."""
    while True:
        remaining = t_target - ops.getTime()
        if remaining <= 1e-9 * dt:
            return True
        if time.monotonic() > deadline:
            return False
        n = max(1, round(remaining / (dt / substeps)))
        if ops.analyze(1, remaining / n) != 0:
            return False


def _start(ops, ground_acceleration: np.ndarray, dt: float, rayleigh: tuple[float, float], numberer: str,
           tolerance: float) -> None:
    """Apply the record ([T] m/s², every dt s) as a uniform horizontal excitation to the built
    model, with Rayleigh damping ``rayleigh`` = (a0, a1) (mass- and initial-stiffness-
    proportional), and set up the Newmark average-acceleration analysis at the regular rung."""
    a0, a1 = rayleigh
    ops.timeSeries("Path", 2, "-dt", dt, "-values", *ground_acceleration.tolist())
    ops.pattern("UniformExcitation", 2, 1, "-accel", 2)
    ops.rayleigh(a0, 0.0, a1, 0.0)
    ops.constraints("Plain")
    ops.numberer(numberer)
    ops.system("BandGeneral")
    _set_rung(ops, RETRY_LADDER[0], tolerance)
    ops.integrator("Newmark", 0.5, 0.25)
    ops.analysis("Transient")


def _record_step(ops, k: int, dt: float, substeps: int, tolerance: float, deadline: float) -> int | None:
    """Integrate record step ``k`` (to t = k·dt): the regular step, then the retry ladder.

    Returns:
        0 when the regular step converged, the depth (1, 2, ...) in `RETRY_LADDER` of the rung
        that completed it (the regular rung set again), None when no rung did.
    """
    if ops.analyze(substeps, dt / substeps) == 0:
        return 0
    for depth, rung in enumerate(RETRY_LADDER[1:], start=1):
        _set_rung(ops, rung, tolerance)
        if _advance_to(ops, k * dt, substeps * rung.substeps, dt, deadline):
            _set_rung(ops, RETRY_LADDER[0], tolerance)
            return depth
    return None


def _timeout(time_limit_s: float, k: int, n_steps: int) -> str:
    """The reason of an analysis that reached its wall-clock limit at record step ``k``."""
    return f"wall-clock limit {time_limit_s:g} s reached at step {k}/{n_steps - 1}"


def _rescued(retried_steps: int, n_steps: int, deepest: int, substeps: int) -> str:
    """The reason of an ok analysis: how many steps the retry ladder rescued, "" when none."""
    if retried_steps == 0:
        return ""
    return (f"retry ladder rescued {retried_steps} of {n_steps - 1} steps (deepest rung {deepest}: "
            f"{RETRY_LADDER[deepest].algorithm[0]}, dt / {substeps * RETRY_LADDER[deepest].substeps})")


def transient(ops, ground_acceleration: np.ndarray, dt: float, *, build: Callable, damping: Callable,
              numberer: str, read: Callable, collapse: Callable, time_limit_s: float, tolerance: float,
              substeps: int, response_shape: tuple[int, ...] = ()) -> tuple[np.ndarray, str, str]:
    """Build the model, then integrate its response to one horizontal record (the retry ladder).

    Args:
        ops: the OpenSees module (`import_opensees`), passed to ``build``, ``damping`` and ``read``.
        ground_acceleration: [T] m/s², sample k at t = k·dt (linear between samples).
        dt: the record's step, s.
        build: ``build(ops)`` wipes the domain, builds the model and applies its gravity load;
            RuntimeError when that does not converge (its message the reason, status "failed").
        damping: ``damping(ops)`` -> (a0, a1) of the built model, C = a0 M + a1 K_init.
        numberer: the OpenSees DOF numberer ("Plain", "RCM").
        read: ``read(ops)`` -> the response after a record step, ``response_shape`` (m; () a float).
        collapse: ``collapse(response)`` -> "" or why it counts as collapsed ("drift 10.2% > ...").
        time_limit_s: wall-clock limit of this analysis (the build included), s.
        tolerance: NormDispIncr tolerance of the regular step, m.
        substeps: integration steps per record step (the excitation is linear in between).
        response_shape: the shape of ``read``'s response after one step, () for a float.

    Returns:
        (response [T, *response_shape] m, row 0 = 0: the whole history when "ok"; up to and
        including the first step ``collapse`` flags when "collapsed", NaN after; all NaN when
        "failed" or "timeout" (no trustworthy prefix);
        status "ok" | "collapsed" | "failed" | "timeout", reason: why it is not ok, or for an ok
        analysis how many steps the retry ladder rescued, "" when none).
    """
    deadline = time.monotonic() + time_limit_s
    n_steps = ground_acceleration.shape[0]
    nan = np.full((n_steps, *response_shape), np.nan)
    try:
        build(ops)
    except RuntimeError as err:
        return nan, "failed", str(err)
    _start(ops, ground_acceleration, dt, damping(ops), numberer, tolerance)
    response = np.zeros((n_steps, *response_shape))
    retried_steps, deepest = 0, 0
    for k in range(1, n_steps):
        if time.monotonic() > deadline:
            return nan, "timeout", _timeout(time_limit_s, k, n_steps)
        depth = _record_step(ops, k, dt, substeps, tolerance, deadline)
        if depth is None:
            if time.monotonic() > deadline:
                return nan, "timeout", _timeout(time_limit_s, k, n_steps)
            return nan, "failed", (f"no convergence at step {k} (t = {k * dt:.3f} s) after the retry ladder "
                                   f"(down to dt / {substeps * RETRY_LADDER[-1].substeps})")
        if depth:
            retried_steps, deepest = retried_steps + 1, max(deepest, depth)
        value = read(ops)
        response[k] = value
        if not np.all(np.isfinite(value)):
            return nan, "failed", f"non-finite displacement at step {k}"
        reason = collapse(value)
        if reason:
            response[k + 1:] = np.nan
            return response, "collapsed", f"{reason} at t = {k * dt:.2f} s"
    return response, "ok", _rescued(retried_steps, n_steps, deepest, substeps)
