"""Lognormal fragility functions fitted by maximum likelihood over intensity stripes.

A fragility function gives the probability that a structure passes a damage state at an
intensity measure x (here the PGA, g): P(DS | x) = Φ(ln(x / θ) / β), with median θ and
dispersion β. With a multiple-stripe analysis (n_j analyses at each of m stripes x_j, z_j of them
past the state) the number past the state at a stripe is binomial, and θ, β maximise

    Σ_j [ z_j ln Φ(ln(x_j / θ) / β) + (n_j - z_j) ln(1 - Φ(ln(x_j / θ) / β)) ]

(Baker 2015, "Efficient analytical fragility function fitting using dynamic structural analysis",
Earthquake Spectra 31(1), eq. 11). The counts may be fractional (the expected count of a
calibrated probability), which the same likelihood takes as it is.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import optimize, special, stats

BETA_BOUNDS = (0.01, 5.0)
"""The dispersions searched: below 0.01 a curve is a step, above 5 it is flat. Stripes that
separate the analyses (none passed up to a stripe, all above it) have no maximum: their curve is
that step, θ between the two stripes (`fit`'s note says so)."""
UNDETERMINED = ("rests on one stripe: the analyses passed (or stayed below) at one stripe only, so theta and beta "
                "are not determined by the stripes (add stripes where it passes)")
"""The note of a fit whose passes (or non-passes) all lie at one stripe: its maximum exists, but θ
and β trade off along a ridge (the frame's CP state, passed at the top stripe alone), so it is
reported and not held to the other side's (`mcgru.fragility.report.summary`)."""
THETA_FACTOR = 100.0
"""The medians searched: within 100 times beyond the stripes' range each way."""


@dataclasses.dataclass(frozen=True)
class Curve:
    """A lognormal fragility function: median ``theta`` (g) and dispersion ``beta``; NaN where
    the stripes do not determine it (``note`` says why: none or all of the analyses passed the
    state, fewer than two stripes)."""

    theta: float
    beta: float
    note: str = ""

    def probability(self, intensity) -> np.ndarray:
        """P(passing the state) at intensities ``intensity`` (g)."""
        x = np.asarray(intensity, dtype=np.float64)
        if not (math.isfinite(self.theta) and math.isfinite(self.beta)):
            return np.full(x.shape, np.nan)
        return stats.norm.cdf(np.log(x / self.theta) / self.beta)


def log_likelihood(theta: float, beta: float, intensity, analyses, passed) -> float:
    """Baker's (2015) binomial log-likelihood (without its constant) of θ, β given the stripes:
    intensities [m] (g), analyses [m] and how many passed the state [m] (fractional allowed)."""
    u = (np.log(np.asarray(intensity, np.float64)) - math.log(theta)) / beta
    z, n = np.asarray(passed, np.float64), np.asarray(analyses, np.float64)
    return float(np.sum(z * special.log_ndtr(u) + (n - z) * special.log_ndtr(-u)))


def fit(intensity, analyses, passed) -> Curve:
    """The maximum-likelihood `Curve` of stripes: intensities [m] (g, > 0), analyses [m] at each
    (a stripe of none is left out) and how many of them passed the state [m] (0 <= passed <=
    analyses; fractional counts allowed). NaN with a note where the stripes do not determine θ
    and β: fewer than two stripes, none or all of the analyses passed."""
    x, n, z = (np.asarray(v, dtype=np.float64) for v in (intensity, analyses, passed))
    keep = n > 0
    x, n, z = x[keep], n[keep], z[keep]
    if len(x) < 2:
        return Curve(math.nan, math.nan, "fewer than two stripes with analyses")
    if z.sum() <= 0:
        return Curve(math.nan, math.nan, "no analysis passed the state")
    if (n - z).sum() <= 0:
        return Curve(math.nan, math.nan, "every analysis passed the state")
    order = np.argsort(x)
    x, n, z = x[order], n[order], z[order]
    separated = _separation(x, n, z)
    if separated is not None:
        return Curve(separated, BETA_BOUNDS[0], "the stripes separate the analyses (none passed below, all above): "
                     "theta between two stripes, beta at its lower bound")
    log_x = np.log(x)
    bounds = [(log_x.min() - math.log(THETA_FACTOR), log_x.max() + math.log(THETA_FACTOR)),
              tuple(math.log(b) for b in BETA_BOUNDS)]

    def negative(params):
        return -log_likelihood(math.exp(params[0]), math.exp(params[1]), x, n, z)

    starts = [(float(np.average(log_x, weights=np.maximum(z, 1e-9))), math.log(0.5)), (float(log_x.mean()), 0.0)]
    best = min((optimize.minimize(negative, start, method="L-BFGS-B", bounds=bounds) for start in starts),
               key=lambda result: result.fun)
    weak = UNDETERMINED if np.count_nonzero(z > 0) < 2 or np.count_nonzero(z < n) < 2 else ""
    return Curve(math.exp(best.x[0]), math.exp(best.x[1]), weak)



def _separation(x: np.ndarray, n: np.ndarray, z: np.ndarray) -> float | None:
    """Where rising stripes ``x`` separate their analyses (none passed at the stripes up to one,
    every one passed above it: the likelihood grows as β falls to 0, no maximum), the geometric
    mean of the two stripes around the step; None otherwise."""
    for i in range(len(x) - 1):
        if not z[:i + 1].any() and (z[i + 1:] == n[i + 1:]).all():
            return math.sqrt(x[i] * x[i + 1])
    return None
