"""The code of the pyfunc model that `mcgru.prediction.serving.log_model` logs (MLflow's "models from code":
MLflow copies this file into the model and runs it when the model is loaded)."""

from mlflow.models import set_model

from mcgru.prediction.serving import SurrogateModel

set_model(SurrogateModel())
