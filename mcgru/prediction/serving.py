"""The best model of a training in MLflow's own format: a pyfunc model that `mlflow models serve`,
`mlflow.pyfunc.load_model` and the model registry use, registered as ``mcgru-<case>-<model>``.

The model (`SurrogateModel`, a `mlflow.pyfunc.PythonModel` around `mcgru.prediction.Predictor`)
holds one artifact, the run's ``best.pt`` (scalers and training ranges inside). Its signature:

* input, one row per prediction: ``ground_acceleration`` (array of double, m/s², as recorded),
  ``dt`` (s; another step than the model's 0.02 s is resampled to it) and the structure by the
  simulator's inputs (double each, their units: ``mass`` and ``stiffness`` for the SDOF cases,
  ``height`` and ``axial_ratio`` for the column);
* param ``allow_extrapolation`` (boolean, default false): as `Predictor.predict`; every row is
  checked against the training ranges before any is predicted;
* output, one row per input row: one array column per response, named as `mcgru predict`'s CSV
  columns (``displacement_m``), at the model's step, with its calibrated band (``displacement_m_lo``,
  ``displacement_m_hi``: `Predictor.band`, at the level the run was scored at) and the
  out-of-range score ``novelty`` (a model trained before bands existed has neither), and that
  step ``dt`` (s).

A request is bounded by the limits of `mcgru.prediction.predictor` (rows, dt, record length and
duration, steps in all) and checked against them before any work; a refusal is HTTP 400 with one
line, an internal error HTTP 500 with one line (its traceback only in the server's log).

The model carries the mcgru it was trained with as a wheel (`package_wheel`: the package's
files, ``mcgru-<version>+<digest>``), and its requirements name that file
(``wheels/mcgru-...whl``) and this MLflow: an environment MLflow builds for it (``mlflow models
serve`` without ``--env-manager local``) installs this code, never a package of that name from a
registry, and mcgru's dependencies as its metadata states them.

The model is logged with explicit `MlflowClient` calls (a LoggedModel linked to the run, never
the global MLflow state, as everywhere in `mcgru.tracking`). A store without a model registry
(a plain file store) gets the model without the registration, with a warning that says so.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import tempfile
import warnings
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
from mlflow.exceptions import MlflowException
from mlflow.models import Model, ModelSignature
from mlflow.protos.databricks_pb2 import INTERNAL_ERROR
from mlflow.types.schema import Array, ColSpec, ParamSchema, ParamSpec, Schema

CHECKPOINT_KEY = "checkpoint"
"""The pyfunc artifact holding the checkpoint."""
GROUND, DT, ALLOW = "ground_acceleration", "dt", "allow_extrapolation"
"""The input columns besides the structure's, and the param."""
NOVELTY = "novelty"
"""The output column of each row's out-of-range score (`mcgru.evaluation.intervals`)."""
MODEL_NAME = "model"
"""The LoggedModel's name in its run."""
MODEL_CODE = Path(__file__).with_name("serving_model.py")
"""The model's code (MLflow's models from code, instead of a pickled object)."""
WHEELS_DIR = "wheels"
"""The model's folder of the mcgru wheel (its requirements name the file relative to the model)."""
WHEEL_SUFFIXES = (".py", ".yaml", ".cpp")
"""The files of the package folder that the wheel holds: the modules and the package data that
pyproject.toml ships (the configs' YAML, the compiled CPU scan's C++ source)."""

_logger = logging.getLogger(__name__)


@contextlib.contextmanager
def _quiet_saving():
    """A model's saving without MLflow's INFO lines (validating the input example ...) and its
    progress bar of copying the local checkpoint into the model."""
    from mlflow.environment_variables import MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR

    loggers = {name: logging.getLogger(name) for name in ("mlflow.pyfunc", "mlflow.models")}
    levels = {name: logger.level for name, logger in loggers.items()}
    bar = os.environ.get(MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR.name)
    os.environ[MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR.name] = "false"
    for logger in loggers.values():
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        for name, logger in loggers.items():
            logger.setLevel(levels[name])
        if bar is None:
            os.environ.pop(MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR.name, None)
        else:
            os.environ[MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR.name] = bar


def package_wheel(folder: Path) -> Path:
    """A wheel of the mcgru that runs here, written into ``folder``: the files of its package
    folder (`WHEEL_SUFFIXES`) and its installed metadata's dependencies, version
    ``<__version__>+<12 hex digits of the files' sha256>`` (the same files give the same wheel,
    byte for byte); ``mcgru-<version>-py3-none-any.whl``. Tens of ms for mcgru's 1 MB of files."""
    import base64
    import hashlib
    import importlib.metadata
    import zipfile

    import mcgru

    root = Path(mcgru.__file__).parent
    files = sorted(Path(directory, name) for directory, _, names in os.walk(root, followlinks=True)  # configs: a link
                   if "__pycache__" not in Path(directory).parts for name in names
                   if Path(name).suffix in WHEEL_SUFFIXES)
    contents = {f"mcgru/{p.relative_to(root).as_posix()}": p.read_bytes() for p in files}
    digest = hashlib.sha256(b"".join(name.encode() + b"\0" + data for name, data in contents.items())).hexdigest()
    version = f"{mcgru.__version__}+{digest[:12]}"
    info = f"mcgru-{version}.dist-info"
    contents[f"{info}/METADATA"] = _wheel_metadata(version, importlib.metadata).encode()
    contents[f"{info}/WHEEL"] = b"Wheel-Version: 1.0\nGenerator: mcgru\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
    contents[f"{info}/entry_points.txt"] = b"[console_scripts]\nmcgru = mcgru.cli:main\n"
    record = [f"{name},sha256={base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b'=').decode()},"
              f"{len(data)}" for name, data in contents.items()]
    contents[f"{info}/RECORD"] = "\n".join([*record, f"{info}/RECORD,,", ""]).encode()
    path = Path(folder) / f"mcgru-{version}-py3-none-any.whl"
    with zipfile.ZipFile(path, "w") as wheel:
        for name, data in contents.items():
            entry = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))  # reproducible
            entry.compress_type, entry.external_attr = zipfile.ZIP_DEFLATED, 0o644 << 16
            wheel.writestr(entry, data)
    return path


def _wheel_metadata(version: str, metadata) -> str:
    """The wheel's METADATA: the installed distribution's requirements, extras and Python
    (none, with a warning, where mcgru runs from a folder that is not installed)."""
    lines = ["Metadata-Version: 2.1", "Name: mcgru", f"Version: {version}"]
    try:
        installed = metadata.metadata("mcgru")
    except metadata.PackageNotFoundError:
        warnings.warn("mcgru is not installed here (no metadata): the model's wheel lists none of its "
                      "dependencies", RuntimeWarning, stacklevel=3)
        return "\n".join([*lines, ""])
    for key in ("Requires-Python", "Provides-Extra", "Requires-Dist"):
        lines += [f"{key}: {value}" for value in installed.get_all(key) or []]
    return "\n".join([*lines, ""])


def registered_name(case: str, model: str) -> str:
    """``mcgru-<case>-<model>``: the registered model of a case's network."""
    return f"mcgru-{case}-{model}"


class SurrogateModel(mlflow.pyfunc.PythonModel):
    """A `Predictor` as a pyfunc model (the module docstring gives its input and output)."""

    def load_context(self, context) -> None:
        from mcgru.prediction import Predictor

        self.predictor = Predictor.from_checkpoint(context.artifacts[CHECKPOINT_KEY])

    def predict(self, context, model_input: pd.DataFrame, params: dict | None = None) -> pd.DataFrame:
        """Responses of every row, every row checked first (`Predictor.prepare`: the limits of a
        request, the training ranges). A bad request (a missing column, a value of the wrong
        type, out of bounds or not finite) is MLflow's INVALID_PARAMETER_VALUE (HTTP 400) with
        a one-line reason; anything else is INTERNAL_ERROR (HTTP 500) with one line naming the
        error's type, its traceback in the server's log, never in the answer."""
        try:
            return self._predict(model_input, _allowed(params))
        except (ValueError, KeyError, TypeError, IndexError) as err:
            raise MlflowException.invalid_parameter_value(_one_line(err)) from None
        except Exception as err:
            _logger.error("mcgru model: unexpected %s on a request", type(err).__name__, exc_info=True)
            raise MlflowException(f"the mcgru model failed on this request ({type(err).__name__}); "
                                  "the server's log has the details", error_code=INTERNAL_ERROR) from None

    def _predict(self, model_input: pd.DataFrame, allow: bool) -> pd.DataFrame:
        from mcgru.prediction.predictor import response_columns
        from mcgru.units import G

        predictor = self.predictor
        records, dts, structures = _request(model_input, predictor.signature.input_names)
        records, structures = predictor.prepare(records, dts, structures, allow_extrapolation=allow,
                                                hint=f"pass the param {ALLOW}=true", label="row")
        responses: list = [None] * len(records)
        lower, upper, novelty = list(responses), list(responses), [math.nan] * len(records)
        for length in {len(r) for r in records}:  # one batch per record length
            rows = [i for i, r in enumerate(records) if len(r) == length]
            batch = predictor.responses(np.stack([records[i] for i in rows]), [structures[i] for i in rows])
            band = predictor.band(batch, [structures[i] for i in rows],
                                  [float(np.abs(records[i]).max()) / G for i in rows]) if predictor.calibrated else None
            for n, i in enumerate(rows):
                responses[i] = batch[n]  # [T, R]
                if band is not None:
                    lower[i], upper[i], novelty[i] = band.lower[n], band.upper[n], float(band.novelty[n])
        table = {}
        for r, c in enumerate(response_columns(predictor.signature)):
            table[c] = [h[:, r].tolist() for h in responses]
            if predictor.calibrated:
                table[f"{c}_lo"], table[f"{c}_hi"] = ([h[:, r].tolist() for h in side] for side in (lower, upper))
        return pd.DataFrame({**table, **({NOVELTY: novelty} if predictor.calibrated else {}),
                             DT: [predictor.dt] * len(responses)})


def _allowed(params: dict | None) -> bool:
    """The param `ALLOW` (a boolean, default false); ValueError naming another value."""
    value = (params or {}).get(ALLOW, False)
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"the param {ALLOW} = {value!r:.40} is not valid; valid: true or false")
    return bool(value)


def _request(model_input, input_names: tuple[str, ...]) -> tuple[list, list, list[dict]]:
    """A request's (records, steps, structures), as given, one per row; ValueError naming the
    missing columns and the model's columns, or the rows past `MAX_ROWS`, before any is read."""
    from mcgru.prediction.predictor import MAX_ROWS

    if not isinstance(model_input, pd.DataFrame):
        raise ValueError(f"the request is a {type(model_input).__name__}, not a table; valid: one row per "
                         f"prediction with the columns {', '.join([GROUND, DT, *input_names])}")
    columns = [GROUND, DT, *input_names]
    missing = [c for c in columns if c not in model_input.columns]
    if missing:
        raise ValueError(f"the request lacks the column(s) {', '.join(missing)}; valid: the columns "
                         f"{', '.join(columns)}")
    if not 1 <= len(model_input) <= MAX_ROWS:
        raise ValueError(f"the request has {len(model_input)} rows; valid: 1 to {MAX_ROWS} rows per request")
    structures = [dict(zip(input_names, values)) for values in zip(*(model_input[c] for c in input_names))]
    return list(model_input[GROUND]), list(model_input[DT]), structures


def _one_line(err: BaseException) -> str:
    """The first line of an error's message (its type where it has none), at most 400 characters."""
    text = (str(err).strip().splitlines() or [""])[0]
    if isinstance(err, KeyError) or not text:
        text = f"{type(err).__name__}: {text}".rstrip(": ")
    return text if len(text) <= 400 else f"{text[:400]}..."


def model_signature(predictor) -> ModelSignature:
    """The pyfunc signature of a predictor's model (the module docstring)."""
    from mcgru.prediction.predictor import response_columns

    inputs = Schema([ColSpec(Array("double"), GROUND), ColSpec("double", DT),
                     *[ColSpec("double", name) for name in predictor.signature.input_names]])
    banded = ("", "_lo", "_hi") if predictor.calibrated else ("",)
    outputs = Schema([*[ColSpec(Array("double"), c + side) for c in response_columns(predictor.signature)
                        for side in banded],
                      *([ColSpec("double", NOVELTY)] if predictor.calibrated else []), ColSpec("double", DT)])
    return ModelSignature(inputs, outputs, params=ParamSchema([ParamSpec(ALLOW, "boolean", False)]))


def input_example(predictor, dm) -> pd.DataFrame:
    """One row: the first test sample's record of ``dm`` (a set-up datamodule) scaled to the
    smallest training PGA, under its first training structure (within the training ranges)."""
    from mcgru.units import G

    ground = dm.fitted_scalers.denormalize("ground_motion", dm.dataset("test")[0]["ground_motion"][:, 0]).numpy()
    ground = ground * (predictor.ranges["pga"][0] * G / np.abs(ground).max())
    structure = dm.structure_table("train")[0]
    return pd.DataFrame({GROUND: [ground.astype(float).tolist()], DT: [predictor.dt],
                         **{name: [structure[name]] for name in predictor.signature.input_names}})


def log_model(client, run_id: str, checkpoint: str | Path, dm) -> str:
    """Log ``checkpoint`` (the run's ``best.pt``) as the run's pyfunc model with its signature
    and an input example (`input_example` of ``dm``), and register it as
    `registered_name`; returns the model's URI (``models:/<name>/<version>``, or
    ``models:/<model id>`` where the store has no registry, with a warning)."""
    from mcgru.prediction import Predictor

    predictor = Predictor.from_checkpoint(checkpoint)
    experiment_id = client.get_run(run_id).info.experiment_id
    logged = client.create_logged_model(experiment_id, name=MODEL_NAME, source_run_id=run_id,
                                        tags={"case": predictor.case, "model": predictor.model})
    with tempfile.TemporaryDirectory(prefix="mcgru-model-") as tmp, _quiet_saving():
        path = Path(tmp) / MODEL_NAME
        wheel = package_wheel(Path(tmp))
        mlflow.pyfunc.save_model(
            path, python_model=str(MODEL_CODE), artifacts={CHECKPOINT_KEY: str(checkpoint)},
            signature=model_signature(predictor), input_example=input_example(predictor, dm),
            mlflow_model=Model(artifact_path=logged.artifact_location, run_id=run_id, model_id=logged.model_id),
            pip_requirements=[f"{WHEELS_DIR}/{wheel.name}", f"mlflow=={mlflow.__version__}"])
        (path / WHEELS_DIR).mkdir()
        wheel.rename(path / WHEELS_DIR / wheel.name)
        client.log_model_artifacts(logged.model_id, str(path))
    client.finalize_logged_model(logged.model_id, "READY")
    client.log_outputs(run_id, [mlflow.entities.LoggedModelOutput(logged.model_id, step=0)])
    name = registered_name(predictor.case, predictor.model)
    try:
        try:
            client.create_registered_model(name)
        except MlflowException as err:
            if err.error_code not in ("RESOURCE_ALREADY_EXISTS", "ALREADY_EXISTS"):
                raise
        # the storage location, not models:/<id>, which MLflow's registry resolves in the global store
        version = client.create_model_version(name, logged.artifact_location, run_id=run_id,
                                              model_id=logged.model_id)
    except MlflowException as err:
        warnings.warn(f"the model of run {run_id} is logged (models:/{logged.model_id}) but not registered as "
                      f"{name}: {str(err).splitlines()[0]}", RuntimeWarning, stacklevel=2)
        return f"models:/{logged.model_id}"
    return f"models:/{name}/{version.version}"
