"""Scoring a trained surrogate: the test of every sample (`scoring`), the metrics in physical
units and how they are printed (`metrics`), and the per-subset tables and figures (`reports`)."""

from mcgru.evaluation.scoring import Evaluation, evaluate, predict

__all__ = ["Evaluation", "evaluate", "predict"]
