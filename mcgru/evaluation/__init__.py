"""Scoring a trained surrogate: the test of every sample (`scoring`), the metrics in physical
units and how they are printed (`metrics`), the calibrated prediction bands and the out-of-range
score (`intervals`), and the per-subset tables and figures (`reports`)."""

from mcgru.evaluation.scoring import Evaluation, calibrate_on_validation, evaluate, predict

__all__ = ["Evaluation", "calibrate_on_validation", "evaluate", "predict"]
