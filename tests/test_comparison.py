"""The paper's comparison in MLflow: `mcgru compare` trains GRU, LSTM and MC-GRU (smoke) under
one parent run that holds the table (with units, rounded) and one figure per question for all the
models; `mcgru compare --runs` builds the same comparison from the runs that exist, training
nothing; the experiment is tagged for the UI's model-training mode and described; the figures
label integer ranks with structures, titles with record ids and every axis with its unit."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from mcgru import tracking
from mcgru.cli import main
from mcgru.comparison import table_columns
from mcgru.config import TrackingConfig
from mcgru.data import cases
from mcgru.evaluation import Evaluation, reports
from mcgru.tracking import descriptions

TABLE_COLUMNS = table_columns(cases.signature("bouc_wen"))  # displacements in m: shown in mm
SDOF = cases.signature("linear")

COMPARE_ARTIFACTS = {"compare/table.csv", "compare/table.json", "compare/subsets.csv", "compare/ci.npz",
                     "compare/every_test_structure.csv", "compare/every_test_structure.json",
                     "compare/mae_ranking.png", "compare/ci_histogram.png", "compare/time_histories.png"}
MODELS = ["gru", "lstm", "mcgru"]


def artifact_files(client: MlflowClient, run_id: str, path: str | None = None) -> set[str]:
    files = set()
    for info in client.list_artifacts(run_id, path):
        files |= artifact_files(client, run_id, info.path) if info.is_dir else {info.path}
    return files


def store(comparison) -> tracking.Store:
    return tracking.Store.from_config(TrackingConfig(tracking_uri=f"sqlite:///{comparison.root}/mlflow.db"))


def read_csv(comparison, run_id: str, path: str) -> pd.DataFrame:
    return pd.read_csv(tracking.download(store(comparison), run_id, path))


def test_compare_logs_one_parent_with_the_papers_table_and_figures_of_all_models(comparison):
    assert comparison.code == 0
    assert "MAE (mm)" in comparison.printed and "training structures" in comparison.printed
    client, [parent] = comparison.client, comparison.parents
    assert sorted(comparison.children) == MODELS
    children = comparison.children
    assert {c.data.tags["mlflow.parentRunId"] for c in children.values()} == {parent.info.run_id}
    assert {m: c.data.params["data.fixed_structure"] for m, c in children.items()} == {
        "gru": "baseline", "lstm": "baseline", "mcgru": "None"}
    assert COMPARE_ARTIFACTS <= artifact_files(client, parent.info.run_id)

    # the table: models x metrics with units, 4 significant digits, the same as the children's scores
    table = read_csv(comparison, parent.info.run_id, "compare/table.csv")
    assert list(table.columns) == ["model", "trained on", *(c for c, _ in TABLE_COLUMNS.values()),
                                   "coverage 90 % (-)", "peak coverage 90 % (-)", "samples", "run id"]
    assert list(table["model"]) == MODELS
    assert list(table["trained on"]) == ["baseline", "baseline", "training structures"]
    assert table["samples"].nunique() == 1  # every model on the fixed structure's test records
    for row in table.itertuples(index=False):
        scores = client.get_run(row[-1]).data.metrics
        assert row[-1] == children[row[0]].info.run_id
        for (name, (column, factor)), value in zip(TABLE_COLUMNS.items(), row[2:7]):
            assert value == float(f"{scores[f'compare/{name}'] * factor:.4g}"), column
        assert row[7] == float(f"{scores['compare/coverage_90']:.4g}")  # each model's band on the same records
    mlflow_table = json.loads(tracking.download(store(comparison), parent.info.run_id,
                                                "compare/table.json").read_text())
    assert mlflow_table["columns"] == list(table.columns) and len(mlflow_table["data"]) == 3

    # Table 11: MC-GRU on every test structure, as its own run's test scored them
    every = read_csv(comparison, parent.info.run_id, "compare/every_test_structure.csv")
    own = read_csv(comparison, children["mcgru"].info.run_id, "test/subsets.csv").sort_values("structure_id")
    assert list(every["model"]) == ["mcgru"] * len(own) and list(every["structure"]) == list(own["name"])
    assert list(every["R² (-)"]) == [float(f"{v:.4g}") for v in own["r2"]]
    assert list(every["MAE (mm)"]) == [float(f"{v * 1e3:.4g}") for v in own["mae"]]
    assert list(every["CI mean (-)"]) == [float(f"{v:.4g}") for v in own["ci_mean"]]
    assert list(every["coverage 90 % (-)"]) == [float(f"{v:.4g}") for v in own["coverage_90"]]
    assert own[["coverage_90", "peak_coverage_90"]].apply(lambda c: c.between(0, 1)).all().all()
    assert (own["width_90"] > 0).all()
    index = own["name"].iloc[0].rpartition("/")[2]
    assert parent.data.metrics[f"mcgru/test/{index}/r2"] == pytest.approx(own["r2"].iloc[0], rel=1e-3)

    # per-subset MAE (a subset: one test record at all its PGAs): ranks 1..n per model, and the
    # sample-weighted mean is the model's pooled MAE (every step is valid in an SDOF case)
    subsets = read_csv(comparison, parent.info.run_id, "compare/subsets.csv")
    for model, rows in subsets.groupby("label"):
        assert sorted(rows["rank_mae"]) == list(range(1, len(rows) + 1))
        assert list(rows.sort_values("rank_mae")["mae"]) == sorted(rows["mae"])
        assert set(rows["record"]) <= {f"farfield/{n}{c}" for n in (4, 15, 22) for c in "ab"}
        pooled = client.get_run(children[model].info.run_id).data.metrics["compare/mae"]
        assert np.average(rows["mae"], weights=rows["n_samples"]) == pytest.approx(pooled, rel=1e-5)
    ci = np.load(tracking.download(store(comparison), parent.info.run_id, "compare/ci.npz"))
    for model in MODELS:
        assert np.nanmean(ci[model]) == pytest.approx(parent.data.metrics[f"{model}/ci_mean"], rel=1e-9)

    # what the UI shows: params, the description, the run type
    assert parent.data.params["models"] == "gru,lstm,mcgru"
    assert parent.data.params["source"] == "trained"
    assert parent.data.params["fixed_structure.stiffness"] == "90000"
    assert {m: parent.data.params[f"{m}.run_id"] for m in MODELS} == {
        m: c.info.run_id for m, c in children.items()}
    note = parent.data.tags[descriptions.NOTE_TAG]
    assert all(c.info.run_id in note for c in children.values())
    assert "mass 220 kg, stiffness 90 kN/m" in note and "mae (m)" in note and "compare/mae_ranking.png" in note
    assert parent.data.tags[descriptions.RUN_TYPE_TAG] == "compare"
    for child in children.values():
        assert child.data.tags[descriptions.RUN_TYPE_TAG] == "train"
        assert f"Child of run `{parent.info.run_id}`" in child.data.tags[descriptions.NOTE_TAG]


def test_the_experiment_is_tagged_for_model_training_and_describes_units_and_run_types(comparison):
    tags = comparison.experiment.tags
    assert tags[descriptions.EXPERIMENT_KIND_TAG] == "custom_model_development"
    note = tags[descriptions.NOTE_TAG]
    for unit_row in ("| `mse` | m² |", "| `mae` | m |", "| `r2` | 1 |", "| `ci_mean` | 1 |"):
        assert unit_row in note
    assert all(f"- `{kind}`, named " in note for kind in ("train", "compare", "study"))
    view = json.loads(tags[descriptions.SHARED_VIEW_PREFIX + descriptions.RUNS_VIEW_KEY])
    assert "metrics.`test/mae`" in view["selectedColumns"]
    assert descriptions.ui_path(comparison.experiment.experiment_id) in note


def test_an_older_experiment_is_tagged_and_a_users_own_description_is_kept(tmp_path):
    the_store = tracking.Store.from_config(TrackingConfig(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db"))
    client = the_store.client()
    old = client.create_experiment("mcgru")  # as mcgru before the UI's tags
    client.set_experiment_tag(old, descriptions.NOTE_TAG, "my own notes")
    assert the_store.experiment_id("mcgru") == old
    tags = client.get_experiment(old).tags
    assert tags[descriptions.EXPERIMENT_KIND_TAG] == "custom_model_development"
    assert tags[descriptions.NOTE_TAG] == "my own notes"
    assert descriptions.SHARED_VIEW_PREFIX + descriptions.RUNS_VIEW_KEY in tags
    new = the_store.experiment_id("other")
    assert "# other: MC-GRU surrogates" in client.get_experiment(new).tags[descriptions.NOTE_TAG]


def test_compare_runs_builds_the_same_comparison_from_existing_runs_without_training(comparison, capsys):
    client, [trained] = comparison.client, comparison.parents
    experiment = comparison.experiment.experiment_id
    ids = [comparison.children[m].info.run_id for m in MODELS]
    before = {r.info.run_id: r for r in client.search_runs([experiment])}
    sets = [a for o in comparison.overrides for a in ("--set", o)]
    assert main(["compare", "--runs", *ids, *sets]) == 0
    printed = capsys.readouterr()
    assert "MAE (mm)" in printed.out and "compare/mae_ranking.png" in printed.err
    assert [line for line in printed.out.splitlines() if line.startswith("scoring ")] == [
        f"scoring {m} (run {i}) on the test records of the fixed structure baseline (table2/53) ({n} of 3)"
        for n, (m, i) in enumerate(zip(MODELS, ids), 1)]
    after = {r.info.run_id: r for r in client.search_runs([experiment])}
    [new] = set(after) - set(before)  # one run more, the comparison: nothing was trained
    parent = after[new]
    assert parent.info.status == "FINISHED" and "mlflow.parentRunId" not in parent.data.tags
    assert parent.data.tags["mcgru.compared_runs"] == ",".join(ids)
    assert parent.data.params["source"] == "existing runs"
    assert "from existing runs" in parent.data.tags[descriptions.NOTE_TAG]
    assert COMPARE_ARTIFACTS <= artifact_files(client, new)
    # the same checkpoints on the same records: the same table, run ids included
    pd.testing.assert_frame_equal(read_csv(comparison, new, "compare/table.csv"),
                                  read_csv(comparison, trained.info.run_id, "compare/table.csv"))
    for key, value in trained.data.metrics.items():
        assert parent.data.metrics[key] == pytest.approx(value, rel=1e-6, abs=1e-12), key
    # the runs compared are left as they were
    for run_id in ids:
        assert after[run_id].data.metrics == before[run_id].data.metrics
        assert after[run_id].data.tags == before[run_id].data.tags
        assert len(client.get_metric_history(run_id, "compare/mae")) == 1


@pytest.mark.parametrize("arguments, message", [
    (["--runs", "0123456789abcdef"], "at least two run ids"),
    (["--runs", "0123456789abcdef", "fedcba9876543210"], "no run '0123456789abcdef'"),
    (["linear", "--runs", "<gru>", "<mcgru>"], "not every run is of case linear"),
    (["--runs", "<gru>", "<mcgru>", "--models", "lstm"], "--models, --config and --print-config do not apply"),
    ([], "give a CASE to train and compare, or --runs"),
])
def test_compare_runs_refuses_in_one_line(arguments, message, comparison, capsys):
    ids = {f"<{m}>": c.info.run_id for m, c in comparison.children.items()}
    count = len(comparison.client.search_runs([comparison.experiment.experiment_id]))
    code = main(["compare", *[ids.get(a, a) for a in arguments],
                 *[a for o in comparison.overrides for a in ("--set", o)]])
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("mcgru compare:")]
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert len(comparison.client.search_runs([comparison.experiment.experiment_id])) == count


def synthetic_evaluation(offset: float, steps: int = 60) -> Evaluation:
    """3 structures x 2 records x 1 PGA; the second record's histories end at step 40 (NaN
    targets after it, as the column case's truncated histories)."""
    structure_id, record_id = np.repeat([0, 1, 2], 2), np.tile([0, 1], 3)
    time = np.arange(steps) * 0.02
    target = np.sin(2 * np.pi * (1 + structure_id[:, None]) * time) * 1e-3 * (1 + record_id[:, None])
    valid = np.where(record_id == 1, 40, steps)
    target[np.arange(steps)[None, :] >= valid[:, None]] = np.nan
    prediction = np.nan_to_num(target) + offset * (1 + structure_id[:, None]) * 1e-4
    return Evaluation(metrics={}, prediction=prediction[..., None], target=target[..., None], valid_steps=valid,
                      drift_length=np.zeros((6, 0)), truncation_drift=np.full(6, np.inf), status=np.zeros(6, int),
                      ci=np.linspace(0.9, 1.0, 6) - offset / 10, structure_id=structure_id,
                      record_id=record_id, pga=np.full(6, 0.5), signature=SDOF)


STRUCTURES = [{"structure_id": i, "name": name, "label": SDOF.label({"mass": m, "stiffness": k}), "mass": m,
               "stiffness": k} for i, (name, m, k) in enumerate([("table2/53", 220.0, 90e3), ("table2/8", 100.0, 20e3),
                                                                  ("test/2", 31_600.0, 2.5e6)])]
RECORDS = [{"record_id": 0, "name": "farfield/4a"}, {"record_id": 1, "name": "farfield/15b"}]


@pytest.fixture
def figures(monkeypatch):
    """The matplotlib figures the plot functions would save, kept open."""
    kept = []
    monkeypatch.setattr(reports, "_save", lambda fig, path: kept.append(fig) or path)
    yield kept
    reports.plt.close("all")


def test_single_run_figures_label_ranks_with_structures_records_by_id_and_units(figures):
    evaluation = synthetic_evaluation(1.0)
    table = reports.subset_table(evaluation, STRUCTURES)
    reports.plot_mae_ranking(table, "ranking.png", signature=SDOF)
    reports.plot_time_histories(evaluation, table, "histories.png", records=RECORDS)
    reports.plot_ci_histogram({"CI": evaluation.ci}, "ci.png")
    ranking, histories, ci = (fig.axes for fig in figures)
    ticks = ranking[0].get_xticks()
    assert list(ticks) == [1, 2, 3]  # one integer tick per rank, none between
    labels = [t.get_text() for t in ranking[0].get_xticklabels()]
    assert labels == ["1\nmass 220 kg\nstiffness 90 kN/m", "2\nmass 100 kg\nstiffness 20 kN/m",
                      "3\nmass 31.6 t\nstiffness 2.5 MN/m"]
    assert ranking[0].get_ylabel() == "MAE (mm)"
    titles = " ".join(ax.get_title() for ax in histories)
    assert "farfield/4a at 0.5 g" in titles and "record 0" not in titles
    assert "best subset (rank 1): mass 220 kg, stiffness 90 kN/m" in titles
    assert {ax.get_ylabel() for ax in histories} == {"displacement (mm)"}
    assert histories[-1].get_xlabel() == "time (s)"
    assert ci[0].get_xlabel().endswith("(1)") and ci[0].get_ylabel() == "probability density (1)"


def test_the_time_histories_shade_the_calibrated_band(figures):
    from mcgru.evaluation.intervals import calibrate

    evaluation = _with_features(synthetic_evaluation(1.0))
    validation = _with_features(synthetic_evaluation(2.0))
    evaluation.calibrate(calibrate(validation, np.zeros((1, 2)), [0.5, 0.5], dt=0.02), "test")
    reports.plot_time_histories(evaluation, reports.subset_table(evaluation, STRUCTURES), "histories.png")
    [histories] = figures
    shaded = [c for ax in histories.axes for c in ax.collections if c.get_label() == "90 % band"]
    assert len(shaded) == len(histories.axes)
    assert "90 % band" in [t.get_text() for t in histories.axes[0].get_legend().get_texts()]


def _with_features(evaluation):
    evaluation.features = np.zeros((len(evaluation.pga), 2))
    return evaluation


def test_comparison_figures_put_every_model_on_shared_axes(figures):
    evaluations = {"gru": synthetic_evaluation(2.0), "lstm": synthetic_evaluation(3.0),
                   "mcgru": synthetic_evaluation(1.0)}
    subsets = reports.comparison_subsets(evaluations, RECORDS)
    # a subset's MAE counts its valid steps only (farfield/15b ends at step 40)
    gru = evaluations["gru"]
    mask = gru.record_id == 1
    by_hand = np.mean(np.abs(gru.prediction[mask, :40] - gru.target[mask, :40]))
    assert subsets.set_index(["label", "record"]).loc[("gru", "farfield/15b"), "mae"] == pytest.approx(by_hand)
    colors = reports.comparison_colors({label: label for label in evaluations})
    assert colors == {"gru": "tab:blue", "lstm": "tab:green", "mcgru": "tab:red"}
    reports.plot_comparison_mae_ranking(subsets, "ranking.png", colors=colors, signature=SDOF)
    reports.plot_comparison_time_histories(evaluations, "histories.png", colors=colors, records=RECORDS)
    (ranked, grouped), histories = (fig.axes for fig in figures)
    assert [line.get_label() for line in ranked.get_lines()] == ["gru", "lstm", "mcgru"]
    assert list(ranked.get_xticks()) == [1, 2]
    assert {t.get_text() for t in grouped.get_xticklabels()} == {"farfield/4a", "farfield/15b"}
    assert len(grouped.patches) == 6  # 2 subsets x 3 models
    assert ranked.get_ylabel() == grouped.get_ylabel() == "MAE (mm)"
    for ax in histories:
        assert [line.get_label() for line in ax.get_lines()][:4] == ["ground truth", "gru", "lstm", "mcgru"]
    assert [ax.get_title() for ax in histories] == ["farfield/15b at 0.5 g", "farfield/4a at 0.5 g"]
    assert histories[0].get_lines()[-1].get_label() == "history ends (drift limit)"
    other = dataclasses.replace(synthetic_evaluation(1.0), record_id=np.zeros(6, int))
    with pytest.raises(ValueError, match="other was scored on other samples than gru"):
        reports.comparison_subsets({"gru": gru, "other": other})


def test_long_comparison_titles_are_wrapped_inside_their_figures(figures):
    # the comparison's titles name the fixed structure's inputs: 130 characters and more
    title = ("frame: every model on the test records of the fixed structure baseline (storey_height "
             "3.6 m, floor_mass 40 t, column_depth 0.56 m)")
    evaluations = {"gru": synthetic_evaluation(2.0), "mcgru": synthetic_evaluation(1.0)}
    colors = reports.comparison_colors({label: label for label in evaluations})
    reports.plot_comparison_mae_ranking(reports.comparison_subsets(evaluations, RECORDS), "ranking.png",
                                        colors=colors, signature=SDOF, title=title)
    reports.plot_ci_histogram({label: e.ci for label, e in evaluations.items()}, "ci.png", colors=colors,
                              title=f"CI distribution of every model\n{title}")
    reports.plot_comparison_time_histories(evaluations, "histories.png", colors=colors, records=RECORDS,
                                           title=title)
    ranking, ci, histories = figures
    # texts: the suptitle
    shown = {"ranking": ranking.texts[0], "ci": ci.axes[0].title, "histories": histories.texts[0]}
    for fig, (name, text) in zip(figures, shown.items()):
        fig.canvas.draw()
        box = text.get_window_extent()
        assert 0 <= box.x0 and box.x1 <= fig.bbox.width, name
    assert shown["ranking"].get_text().replace("\n", " ") == title
    assert shown["ci"].get_text().startswith("CI distribution of every model\nframe: every model")
    assert shown["ci"].get_text().replace("\n", " ") == f"CI distribution of every model {title}"
