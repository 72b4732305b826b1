"""The paper's comparison protocol (Tables 6 and 12, CI figures): generalising models against
GRU/LSTM trained on one fixed structure, all scored on that structure's test records.

GRU and LSTM see only the fixed structure (Bouc-Wen: k = 90 kN/m, m = 220 kg; column: test
column 2); MC-GRU and the `_static` models are trained on the training structures, for which the
fixed structure is unseen. `compare` trains each model in a child run; `compare_runs` takes runs
that exist (tuned runs, runs of other days) and trains nothing: each run's checkpoint is loaded
and scored on the same test records. Either way one parent MLflow run holds, for all the models
at once, the table (models x metrics, with units), the per-subset MAE ranking, the CI
distributions and the same records' time histories (`log_comparison`).
"""

from __future__ import annotations

import dataclasses
import datetime
import re
import tempfile
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
from mlflow.utils.mlflow_tags import MLFLOW_RUN_NAME

from mcgru import tracking
from mcgru.config import TrackingConfig, apply_overrides, load_config, merge, parse_override, print_config, section
from mcgru.data.cases import fixed_structure_names, load_case
from mcgru.evaluation import Evaluation, evaluate, reports
from mcgru.surrogate import checkpoints
from mcgru.tracking import descriptions
from mcgru.training import datamodule, train
from mcgru.units import common_unit, display, squared

FIXED_STRUCTURE_MODELS = ("gru", "lstm")
GENERALISING_MODELS = ("mcgru", "gru_static", "lstm_static")
PAPER_MODELS = ("gru", "lstm", "mcgru")
"""The models of the paper's Tables 6 and 12: what `compare` trains unless told otherwise."""
PREFIX = "compare"
FOLDER = "compare"
TRAINING_STRUCTURES = "training structures"
COMPARED_RUNS_TAG = "mcgru.compared_runs"
def table_columns(signature) -> dict[str, tuple[str, float]]:
    """Metric name -> (column of the comparison tables, factor from SI units), in the unit of
    the responses (`mcgru.units.display`: metres as mm, "MSE (mm²)", "MAE (mm)")."""
    unit = common_unit(r.unit for r in signature.responses)
    (mse_factor, mse_unit), (mae_factor, mae_unit) = display(squared(unit)), display(unit)
    return {"mse": (f"MSE ({mse_unit})", mse_factor), "mae": (f"MAE ({mae_unit})", mae_factor),
            "r2": ("R² (-)", 1.0), "ci_mean": ("CI mean (-)", 1.0), "ci_median": ("CI median (-)", 1.0)}


@dataclasses.dataclass
class Compared:
    """One model of a comparison: its label (the model's name, made unique), the run that trained
    it and its evaluation on the fixed structure's test records."""

    label: str
    model: str
    trained_on: str
    run_id: str
    run_name: str
    evaluation: Evaluation


def compare(case: str, preset: str = "paper", *, overrides=(), models=PAPER_MODELS,
            fixed_structure: str | None = None, config_files=(), print_only: bool = False) -> pd.DataFrame | None:
    """Train every model of `models` and score it on the fixed structure's test records.

    Args:
        case: one of `mcgru.data.CASES` with a fixed structure.
        preset: one of `mcgru.data.PRESETS` (data size and training length).
        overrides: ``key=value`` strings applied last to every model's config (``--set``).
        models: the names of the models to train, in order (`mcgru.models.MODEL_NAMES`).
        fixed_structure: which of the case's fixed structures to score on (and to train `FIXED_STRUCTURE_MODELS`
            on); None: its first.
        config_files: the user's own YAML layers of every model's config.
        print_only: print each model's merged config and return None, training nothing.

    Returns:
        `comparison_table`: one row per model (MSE mm², MAE mm, R², CI, samples, run id).

    Raises:
        ValueError: the case has no fixed structure, or a bad model / preset / override; all
            configs are validated before anything trains.
    """
    fixed = _fixed_structure(case, fixed_structure)
    configs = {model: load_config(case, model, preset, [
        *overrides, *([f"data.fixed_structure={fixed}"] if model in FIXED_STRUCTURE_MODELS else [])],
        config_files=config_files) for model in models}
    if print_only:
        for model, config in configs.items():
            print(f"# {model}\n{print_config(config)}")
        return None
    first = next(iter(configs.values()))
    store = tracking.Store.from_config(first)
    client = store.client()
    parent = _open_parent(store, first.tracking.experiment, case, preset, fixed)
    compared, dm = [], None
    try:
        for number, (model, config) in enumerate(configs.items(), 1):
            on = (f"the fixed structure {_fixed_text(case, fixed)}" if model in FIXED_STRUCTURE_MODELS
                  else f"the {TRAINING_STRUCTURES}")
            _heading(f"training {model} on {on}", number, len(configs))
            result = train(config, parent_run_id=parent)
            module = checkpoints.load_module(tracking.download(store, result["run_id"], tracking.CHECKPOINT_ARTIFACT))
            dm = datamodule(config, scalers=module.scalers, fixed_structure=fixed)
            evaluation = evaluate(module, dm, prefix=PREFIX, accelerator=config.trainer.accelerator)
            tracking.log_metrics(client, result["run_id"], evaluation.metrics)
            compared.append(Compared(model, model, fixed if model in FIXED_STRUCTURE_MODELS else TRAINING_STRUCTURES,
                                     result["run_id"], client.get_run(result["run_id"]).info.run_name, evaluation))
        return log_comparison(client, parent, case, preset, fixed, compared, dm, existing=False)
    except BaseException:
        client.set_terminated(parent, "FAILED")
        raise


def compare_runs(run_ids, *, overrides=(), fixed_structure: str | None = None,
                 case: str | None = None) -> pd.DataFrame:
    """The comparison of existing runs, training nothing: each run's checkpoint
    (`checkpoint/best.pt`) is scored on the fixed structure's test records and one new parent run
    logs the comparison (the runs themselves are left as they are).

    Args:
        run_ids: runs of `mcgru train` (or `compare` children, tuning trials) of one case.
        overrides: ``key=value`` applied to every run's config (e.g. ``data.data_dir=...``);
            the ``tracking.*`` ones also name the store the runs are in.
        fixed_structure: default: the one the fixed-structure runs were trained on, else the
            case's first.
        case: if given, every run must be of this case.

    Raises:
        ValueError: an unknown run or one without a checkpoint; runs of different cases,
            presets or test sets; a run trained on another fixed structure than the one scored.
    """
    run_ids = list(dict.fromkeys(run_ids))
    if len(run_ids) < 2:
        raise ValueError("--runs needs at least two run ids to compare")
    store = tracking.Store.from_config(tracking_section(overrides))
    runs, configs = {}, {}
    for run_id in run_ids:
        runs[run_id] = store.find_run(run_id)  # a store that is not there is not made
        configs[run_id] = apply_overrides(tracking.run_config(store, run_id), overrides)
    client = store.client()
    _check_same_test_set(configs, case)
    first = next(iter(configs.values()))
    trained_on_fixed = {c.data.fixed_structure for c in configs.values()} - {None}
    if len(trained_on_fixed) > 1:
        raise ValueError(f"the runs were trained on different fixed structures ({', '.join(sorted(trained_on_fixed))})")
    fixed = _fixed_structure(first.case, fixed_structure or next(iter(trained_on_fixed), None))
    for run_id, config in configs.items():
        if config.data.fixed_structure not in (None, fixed):
            raise ValueError(f"run {run_id} was trained on the fixed structure "
                             f"{config.data.fixed_structure!r} only, not on {fixed!r}")
    labels = _labels({run_id: config.model.name for run_id, config in configs.items()})
    compared, dm = [], None
    for number, (run_id, config) in enumerate(configs.items(), 1):
        _heading(f"scoring {labels[run_id]} (run {run_id}) on the test records of the fixed structure "
                 f"{_fixed_text(first.case, fixed)}", number, len(configs))
        module = checkpoints.load_module(tracking.download(store, run_id, tracking.CHECKPOINT_ARTIFACT))
        dm = datamodule(config, scalers=module.scalers, fixed_structure=fixed)
        evaluation = evaluate(module, dm, prefix=PREFIX, accelerator=config.trainer.accelerator)
        compared.append(Compared(labels[run_id], config.model.name, config.data.fixed_structure or TRAINING_STRUCTURES,
                                 run_id, runs[run_id].info.run_name, evaluation))
    parent = _open_parent(store, first.tracking.experiment, first.case, first.data.preset, fixed)
    try:
        return log_comparison(client, parent, first.case, first.data.preset, fixed, compared, dm, existing=True)
    except BaseException:
        client.set_terminated(parent, "FAILED")
        raise


def tracking_section(overrides) -> TrackingConfig:
    """The `tracking` section that ``key=value`` overrides give (defaults for the rest)."""
    raw = {}
    for text in overrides:
        raw = merge(raw, parse_override(text))
    return section(TrackingConfig, raw.get("tracking", {}))


def _fixed_structure(case: str, fixed_structure: str | None) -> str:
    names = fixed_structure_names(case)
    if not names:
        raise ValueError(f"case {case!r} has no fixed structure to compare on")
    fixed = fixed_structure or names[0]
    if fixed not in names:
        raise ValueError(f"unknown fixed structure {fixed!r}; valid: {', '.join(names)}")
    return fixed


def _fixed_text(case: str, fixed: str) -> str:
    """``baseline (test/2)``: a fixed structure's name and the structure it is."""
    return f"{fixed} ({load_case(case)['fixed_structures'][fixed]})"


def _heading(text: str, number: int, total: int) -> None:
    """``training gru on ... (1 of 3)``: which model of a comparison the lines below are about."""
    print(f"{text} ({number} of {total})", flush=True)


def _check_same_test_set(configs: dict, case: str | None) -> None:
    """Every run of one case, preset and ground-motion set (so all are scored on one test set)."""
    for what, value in (("case", lambda c: c.case), ("preset", lambda c: c.data.preset),
                        ("ground-motion set", lambda c: c.data.ground_motion_set)):
        values = {run_id: value(config) for run_id, config in configs.items()}
        if what == "case" and case is not None and set(values.values()) != {case}:
            raise ValueError(f"not every run is of case {case}: "
                             + ", ".join(f"{r} {v}" for r, v in values.items()))
        if len(set(values.values())) > 1:
            hint = " (pass --set data.preset=NAME to score all on one preset's test set)" if what == "preset" else ""
            raise ValueError(f"the runs differ in {what}: "
                             + ", ".join(f"{r} {v}" for r, v in values.items()) + hint)


def _labels(models: dict[str, str]) -> dict[str, str]:
    """Run id -> label: the model's name, with the run id's first 8 characters when repeated."""
    counts = pd.Series(list(models.values())).value_counts()
    return {run_id: model if counts[model] == 1 else f"{model}-{run_id[:8]}"
            for run_id, model in models.items()}


def _open_parent(store, experiment: str, case: str, preset: str, fixed: str) -> str:
    time = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    return store.client().create_run(
        store.experiment_id(experiment),
        tags={MLFLOW_RUN_NAME: f"{case}-compare-{time}", "case": case, "preset": preset,
              "model": "compare", "fixed_structure": fixed, "git_commit": tracking.git_commit(),
              descriptions.RUN_TYPE_TAG: "compare"},
    ).info.run_id


def comparison_table(compared: list[Compared]) -> pd.DataFrame:
    """One row per model: model, trained on, MSE (mm²), MAE (mm), R² (-), CI mean and median (-)
    to 4 significant digits (`table_columns`), samples, run id."""
    rows = []
    columns = table_columns(compared[0].evaluation.signature)
    for entry in compared:
        scores = {k.split("/", 1)[1]: v for k, v in entry.evaluation.metrics.items()}
        rows.append({"model": entry.label, "trained on": entry.trained_on,
                     **{column: float(f"{scores[name] * factor:.4g}")
                        for name, (column, factor) in columns.items()},
                     **coverage_columns(scores),
                     "samples": int(scores["n_samples"]), "run id": entry.run_id})
    return pd.DataFrame(rows)


def coverage_columns(scores) -> dict[str, float]:
    """``coverage 90 % (-)`` and ``peak coverage 90 % (-)`` of a model's calibrated bands, from its
    scores by name (``coverage_90``, `mcgru.evaluation.intervals`); none for a model without bands."""
    return {f"{name.replace('_', ' ').rsplit(' ', 1)[0]} {name.rsplit('_', 1)[1]} % (-)": float(f"{scores[name]:.4g}")
            for name in scores.keys() if re.fullmatch(r"(peak_)?coverage_[\d.]+", name)}


def every_test_structure(client, compared: list[Compared]) -> pd.DataFrame:
    """The paper's Table 11 for every model trained on the training structures: one row per
    (model, test structure) from its run's own test (`test/subsets.csv`, every test structure,
    not only the fixed one): structure, its inputs, MSE (mm²), MAE (mm), R², CI mean, samples and
    exceedance counts where the case has a truncation drift. Empty without such a model."""
    rows = []
    for entry in compared:
        if entry.trained_on != TRAINING_STRUCTURES:
            continue
        signature = entry.evaluation.signature
        with tempfile.TemporaryDirectory() as tmp:
            subsets = pd.read_csv(client.download_artifacts(entry.run_id, tracking.SUBSETS_ARTIFACT, tmp))
        for _, subset in subsets.sort_values("structure_id").iterrows():
            row = {"model": entry.label, "structure": subset["name"]}
            row.update({key: subset[key] for key in signature.input_names if key in subset})
            row.update({column: float(f"{subset[name] * factor:.4g}") for name, (column, factor)
                        in table_columns(signature).items() if name in subset})
            row.update(coverage_columns(subset))
            row["samples"] = int(subset["n_samples"])
            row.update({key: subset[key] for key in ("n_truncated", "exceed_tp", "exceed_fn", "exceed_fp")
                        if key in subset})
            rows.append(row)
    return pd.DataFrame(rows)


def log_comparison(client, parent: str, case: str, preset: str, fixed: str, compared: list[Compared],
                   dm, *, existing: bool) -> pd.DataFrame:
    """Log a comparison into run `parent` and finish it: its description, params, the metrics
    `<label>/<name>` (SI units), and under `compare/` the table (CSV and MLflow table), the
    per-subset MAE, the figures and the per-sample CI; for the models trained on the training
    structures also every test structure's scores (`every_test_structure`: CSV, MLflow table and
    metrics `<label>/test/<index>/<name>`); returns `comparison_table`."""
    structure = dm.structure_table("test")[0]
    records = dm.record_table("test")
    signature = dm.signature
    models = [{"label": c.label, "model": c.model, "trained_on": c.trained_on, "run_id": c.run_id,
               "run_name": c.run_name} for c in compared]
    client.set_tag(parent, descriptions.NOTE_TAG,
                   descriptions.comparison_run(case, fixed, structure, models, existing=existing))
    client.set_tag(parent, COMPARED_RUNS_TAG, ",".join(c.run_id for c in compared))
    params = {"case": case, "preset": preset, "fixed_structure": fixed,
              **{f"fixed_structure.{name}": f"{structure[name]:.6g}" for name in signature.input_names},
              "models": ",".join(c.label for c in compared),
              "source": "existing runs" if existing else "trained", "test_records": len(records),
              **{f"{c.label}.run_id": c.run_id for c in compared},
              **{f"{c.label}.trained_on": c.trained_on for c in compared}}
    client.log_batch(parent, params=[mlflow.entities.Param(k, str(v)) for k, v in params.items()])
    tracking.log_metrics(client, parent, {f"{c.label}/{k.split('/', 1)[1]}": v
                                          for c in compared for k, v in c.evaluation.metrics.items()})
    table = comparison_table(compared)
    evaluations = {c.label: c.evaluation for c in compared}
    colors = reports.comparison_colors({c.label: c.model for c in compared})
    legend = {c.label: f"{c.label} ({c.trained_on})" for c in compared}
    title = (f"{case}: every model on the test records of the fixed structure {fixed} "
             f"({structure['label']})")
    subsets = reports.comparison_subsets(evaluations, records)
    client.log_table(parent, data=table, artifact_file=f"{FOLDER}/table.json")
    every_structure = every_test_structure(client, compared)
    if len(every_structure):
        client.log_table(parent, data=every_structure, artifact_file=f"{FOLDER}/every_test_structure.json")
        tracking.log_metrics(client, parent, {
            f"{row['model']}/test/{row['structure'].rpartition('/')[2]}/{name}": row[column] / factor
            for _, row in every_structure.iterrows() for name, (column, factor) in table_columns(signature).items()
            if column in row})
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        table.to_csv(tmp / "table.csv", index=False)
        if len(every_structure):
            every_structure.to_csv(tmp / "every_test_structure.csv", index=False)
        subsets.to_csv(tmp / "subsets.csv", index=False)
        reports.plot_comparison_mae_ranking(subsets, tmp / "mae_ranking.png", colors=colors, legend=legend,
                                            signature=signature, title=title)
        reports.plot_ci_histogram({c.label: c.evaluation.ci for c in compared},
                                  tmp / "ci_histogram.png", colors=colors,
                                  title=f"CI distribution of every model\n{title}")
        reports.plot_comparison_time_histories(evaluations, tmp / "time_histories.png", colors=colors,
                                               legend=legend, records=records, title=title)
        np.savez(tmp / "ci.npz", **{c.label: c.evaluation.ci for c in compared})
        client.log_artifacts(parent, str(tmp), FOLDER)
    client.set_terminated(parent, "FINISHED")
    table.attrs.update(run_id=parent, experiment_id=client.get_run(parent).info.experiment_id,
                       tracking_uri=client.tracking_uri)
    return table
