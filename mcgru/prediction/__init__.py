"""Predictions of a trained surrogate: the `Predictor` that the Python API (`mcgru.load`),
`mcgru predict` and the MLflow model share (`predictor`, with the limits of what one call may
ask), and the model in MLflow's own format that `mlflow models serve` runs (`serving`)."""

from mcgru.prediction.predictor import (
                                        EXTRAPOLATION_HINT,
                                        EXTRAPOLATION_LIMIT,
                                        MAX_DT_S,
                                        MAX_DURATION_S,
                                        MAX_RECORD_SAMPLES,
                                        MAX_REQUEST_STEPS,
                                        MAX_ROWS,
                                        MIN_DT_S,
                                        Band,
                                        ExtrapolationWarning,
                                        HistorySummary,
                                        Predictor,
                                        Structure,
                                        load,
                                        out_of_range,
                                        refuse_outside,
                                        report,
                                        response_columns,
                                        structure_of,
                                        summarize,
                                        truncation_drift_of,
)

__all__ = ["EXTRAPOLATION_HINT", "EXTRAPOLATION_LIMIT", "MAX_DT_S", "MAX_DURATION_S", "MAX_RECORD_SAMPLES",
           "MAX_REQUEST_STEPS", "MAX_ROWS", "MIN_DT_S", "Band", "ExtrapolationWarning", "HistorySummary", "Predictor",
           "Structure", "load", "out_of_range", "refuse_outside", "report", "response_columns", "structure_of",
           "summarize", "truncation_drift_of"]
