"""What the MLflow UI shows about the project: the experiment's description and each run's.

MLflow keeps a description as the tag `NOTE_TAG` (Markdown) of an experiment or a run. The UI's
mode (GenAI: traces, judges, prompts; model training: runs, metrics, artifacts) comes in MLflow
3.18 from the address (`WORKFLOW_QUERY`) or the UI's own toggle, and from the experiment tag
`EXPERIMENT_KIND_TAG` (`MODEL_TRAINING`) only where the toggle is off: the project sets the tag
and prints addresses with the query. The units come from `mcgru.evaluation.metrics.UNITS`; figures are in mm and s.
"""

from __future__ import annotations

import json

from mcgru.evaluation.metrics import UNITS

NOTE_TAG = "mlflow.note.content"
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
MODEL_TRAINING = "custom_model_development"
WORKFLOW_QUERY = "workflowType=machine_learning"
"""The UI's query parameter of model-training mode: MLflow 3.18's UI takes its mode from it (or
from its own toggle, kept in the browser) and no longer from `EXPERIMENT_KIND_TAG`."""
SHARED_VIEW_PREFIX = "mlflow.sharedViewState."
RUNS_VIEW_KEY = "mcgru-metrics"
"""A view of the run list that the UI loads from the experiment tag `SHARED_VIEW_PREFIX` + key
(``?viewStateShareKey=<key>``): the metric columns of `RUNS_VIEW_COLUMNS`, a wide run name."""
RUNS_VIEW_COLUMNS = ("metrics.`test/mae`", "metrics.`test/r2`", "metrics.`test/ci_mean`",
                     "metrics.`compare/mae`", "metrics.`compare/ci_mean`",
                     "tags.`case`", "tags.`model`", "tags.`preset`")
RUN_TYPE_TAG = "mcgru.run_type"
"""`train`, `compare`, `study` or `fragility`: which of the `RUN_TYPES` a run is."""

RUN_TYPES = {
    "train": ("`<case>-<model>-<UTC time>`", "`mcgru train` (and each model of a comparison, each "
              "trial of a study): one model trained on one case, tested on the case's test set"),
    "compare": ("`<case>-compare-<UTC time>`", "`mcgru compare`: GRU/LSTM trained on one fixed "
                "structure against MC-GRU and the `_static` models trained on the training "
                "structures, all scored on the fixed structure's test records (the paper's Tables 6 "
                "and 12, its CI figures); `mcgru compare --runs ID ...` builds one from existing runs"),
    "study": ("`study-<name>`", "`mcgru tune`: an Optuna study; its trials "
              "(`<study>-trial-<n>`) are its child runs"),
    "fragility": ("`<case>-fragility-<UTC time>`", "`mcgru fragility`: fragility curves of structures from a "
                  "trained model (tag `mcgru.model_run_id`), checked against the simulator with --check"),
}

TRAIN_ARTIFACTS = (
    ("config.yaml", "the resolved config the run was trained with"),
    ("checkpoint/best.pt", "the best checkpoint (`mcgru predict`, `mcgru evaluate`, `mcgru compare --runs`)"),
    ("test/subsets.csv, test/subsets.json", "one row per test structure: its inputs and features "
     "(e.g. mass kg, stiffness N/m), mse (m²), mae (m), r2, ci_mean, rank_mae"),
    ("test/mae_ranking.png", "MAE (mm) of every test structure in ascending order (the paper's MAE distribution)"),
    ("test/time_histories.png", "the response (displacement, mm) vs time (s) of the best, median and worst "
     "structures under the same records, ground truth and prediction"),
    ("test/ci_histogram.png", "distribution of the per-sample correlation index CI"),
    ("test/predictions.npz", "every test prediction [sample, step, response] (m) with the response names, "
     "structure_id, record_id, pga (g), valid_steps"),
)

COMPARE_ARTIFACTS = (
    ("compare/table.csv, compare/table.json", "one row per model: MSE (mm²), MAE (mm), R², CI mean and "
     "median, samples, the run scored (4 significant digits; the metrics hold full precision in m)"),
    ("compare/mae_ranking.png", "MAE (mm) per test record of every model, ranked, on shared axes"),
    ("compare/ci_histogram.png", "the CI distributions of every model, overlaid"),
    ("compare/time_histories.png", "the same records' displacement histories (mm): ground truth and every model"),
    ("compare/subsets.csv", "MAE (m) and rank of every model on every test record"),
    ("compare/ci.npz", "the per-sample CI of every model"),
)


def _table(header: tuple[str, ...], rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def metrics_table(prefixes: str = "`train/`, `val/`, `test/`, `compare/` and a ground-motion "
                  "set's (`mcgru evaluate`, e.g. `nearfield_pulse/`)") -> str:
    """Markdown table of every metric name, its unit and its meaning."""
    rows = [(f"`{name}`", unit, meaning) for name, (unit, meaning) in UNITS.items()]
    return (f"Metric keys are `<prefix>/<name>` with prefixes {prefixes}; units are SI, `1` is "
            "dimensionless.\n\n" + _table(("name", "unit", "meaning"), rows))


def runs_view() -> str:
    """The JSON of the shared run-list view `RUNS_VIEW_KEY` (what the UI's "share" writes)."""
    return json.dumps({"searchFilter": "", "orderByKey": "attributes.start_time", "orderByAsc": False,
                       "startTime": "ALL", "lifecycleFilter": "Active", "datasetsFilter": [],
                       "modelVersionFilter": "All Runs", "selectedColumns": list(RUNS_VIEW_COLUMNS),
                       "columnOrder": ["attributes.`Run Name`"],  # the UI sizes the columns listed here
                       "columnWidths": {"attributes.`Run Name`": 330}})


def ui_path(experiment_id: str, run_id: str | None = None, tab: str = "") -> str:
    """The UI's route (after ``#``) of an experiment's run list, or of a run (``tab``: e.g.
    ``artifacts/compare/mae_ranking.png``), in model-training mode."""
    if run_id is None:
        return f"/experiments/{experiment_id}/runs?viewStateShareKey={RUNS_VIEW_KEY}&{WORKFLOW_QUERY}"
    return f"/experiments/{experiment_id}/runs/{run_id}{'/' + tab if tab else ''}?{WORKFLOW_QUERY}"


def experiment(name: str, experiment_id: str) -> str:
    """The description of experiment ``name``: the project, its run types, the metrics' units."""
    return "\n".join([
        f"# {name}: MC-GRU surrogates of structural earthquake response",
        "",
        "Runs of `mcgru` (MC-GRU: a GRU whose cells take the structure's features, "
        "mass and stiffness in the paper, so one network predicts the response histories of many "
        "structures under ground accelerations; GRU and LSTM trained on one structure are the "
        "paper's baselines). Cases: `linear` and `bouc_wen` SDOF oscillators, `column` (an RC column "
        "in OpenSees), and any a user adds (docs/adding-a-case.md).",
        "",
        "## Run types (tag `mcgru.run_type`)",
        "",
        *(f"- `{kind}`, named {run_name}: {what}" for kind, (run_name, what) in RUN_TYPES.items()),
        "",
        "## Metrics and their units",
        "",
        metrics_table(),
        "",
        "A comparison run logs `<model>/<name>` (e.g. `mcgru/mae`, m). "
        "Figures show responses in their units, metres as millimetres (mm), and time in seconds (s).",
        "",
        "## Where to look",
        "",
        "- A training run: *Artifacts* → `test/` (per-structure table, MAE ranking, time histories, CI).",
        "- A comparison: *Artifacts* → `compare/` (one figure per question for all its models, the table).",
        f"- [The run list with the metric columns](#{ui_path(experiment_id)}) (test/mae, test/r2, "
        "test/ci_mean, compare/mae, ...); or *Columns* → Metrics.",
        f"- The UI's *Model training* mode (top left) or `?{WORKFLOW_QUERY}` in the address shows runs, "
        "models and artifacts.",
    ])


def training_run(config, *, parent_run_id: str | None = None) -> str:
    """The description of one training run of ``config`` (a `mcgru.config.Config`)."""
    fixed = config.data.fixed_structure
    trained_on = (f"the fixed structure `{fixed}` only" if fixed
                  else "the case's training structures")
    lines = [
        f"**{config.model.name}** trained on case **{config.case}** (preset `{config.data.preset}`), "
        f"on {trained_on}, records `{config.data.ground_motion_set}`; tested on "
        + ("the fixed structure's test records." if fixed else "the test structures x test records."),
        "",
    ]
    if parent_run_id:
        lines += [f"Child of run `{parent_run_id}` (a comparison or a study).", ""]
    lines += [
        "Metrics: `train/loss`, `val/loss` (normalised MSE, 1), `val/*` and `test/*`: mse (m²), "
        "mae (m), r2 (1), ci_mean / ci_median (1), n_samples; `best_epoch`. "
        "The experiment's description lists every unit.",
        "",
        "Artifacts:",
        "",
        *(f"- `{path}`: {what}" for path, what in TRAIN_ARTIFACTS),
    ]
    return "\n".join(lines)


def comparison_run(case: str, fixed_structure: str, structure: dict, models: list[dict],
                   *, existing: bool) -> str:
    """The description of a comparison run.

    Args:
        case: the case's name (`mcgru.data.CASES`).
        fixed_structure: the name of the case's fixed structure every model is scored on.
        structure: the fixed structure's row of `structure_table` (name, label: its inputs).
        models: one mapping per model: label, model, trained_on, run_id, run_name.
        existing: built from existing runs (`mcgru compare --runs`) rather than trained here.
    """
    how = ("from existing runs (`mcgru compare --runs`, nothing trained)" if existing
           else "by `mcgru compare`: each model trained in a child run")
    rows = ((f"`{m['label']}`", m["model"], m["trained_on"], f"`{m['run_name']}` (`{m['run_id']}`)")
            for m in models)
    return "\n".join([
        f"**Comparison on case {case}**, built {how}. Every model is scored on the test records of "
        f"the fixed structure `{fixed_structure}` ({structure['name']}: {structure['label']}), which the "
        "generalising models never saw in training.",
        "",
        _table(("label", "model", "trained on", "run"), rows),
        "",
        "Metrics: `<label>/<name>`: mse (m²), mae (m), r2 (1), ci_mean / ci_median (1), n_samples.",
        "",
        "Artifacts:",
        "",
        *(f"- `{path}`: {what}" for path, what in COMPARE_ARTIFACTS),
    ])


def study_run(case: str, model: str, preset: str, study: str, metric: str, direction: str) -> str:
    """The description of an Optuna study's parent run."""
    return (f"**Optuna study `{study}`**: tunes {model} on case {case} (preset `{preset}`) to "
            f"{direction} `{metric}` (unit: see the experiment's description). Each trial is one "
            "training at one rung of its successive halving, a child run (`<study>-trial-<n>`, tags "
            "`optuna.state`, `optuna.rung`); the target rung's best keeps its checkpoint; the tuned config "
            "is written to `<home>/tuned/<case>-<model>-<preset>.yaml`.")
