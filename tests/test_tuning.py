"""Optuna studies: a real 4-trial smoke study with 2 worker processes, its budget raised to 6
once; a failing trial recorded with its reason; the MLflow parent/child runs; the tuned YAML
that train accepts. (Several processes on one PostgreSQL study: tests/test_cluster_optuna.py.)"""

from __future__ import annotations

from pathlib import Path

import optuna
import pytest
import yaml
from mlflow import MlflowClient
from optuna.trial import TrialState

from mcgru import descriptions, training, tuning
from mcgru.cli import main
from mcgru.config import flatten
from mcgru.models import MODELS

TEST_SPACE = """
defaults:
  objective: {metric: val/loss, direction: minimize}
  sampler: {seed: 7, n_startup_trials: 2}
  pruner: {name: median, n_startup_trials: 1, n_warmup_steps: 0}
  parameters:
    model.hidden_size: {type: int, low: 4, high: 12}
    model.num_layers: {type: int, low: 1, high: 2}
models:
  mcgru: {}
"""


@pytest.fixture(scope="module")
def smoke_study(tmp_path_factory):
    """A study of 4 trials by 2 workers, the first one enqueued with an impossible size (it
    counts in the 4); then the same command with --trials 6. Returns what the tests inspect."""
    tmp = tmp_path_factory.mktemp("tune")
    space = tmp / "space.yaml"
    space.write_text(TEST_SPACE)
    storage = f"sqlite:///{tmp}/optuna.db"
    tracking_uri = f"sqlite:///{tmp}/mlruns/mlflow.db"
    overrides = [f"tracking.tracking_uri={tracking_uri}", f"data.data_dir={tmp / 'data'}"]
    command = [
        "tune", "linear", "--model", "mcgru", "--preset", "smoke", "--workers", "2",
        "--storage", storage, "--study", "smoke", "--search-space", str(space),
        "--tuned-dir", str(tmp / "tuned"), *(f"--set={o}" for o in overrides),
    ]
    study = optuna.create_study(study_name="smoke", storage=storage)
    study.enqueue_trial({"model.hidden_size": 0, "model.num_layers": 1})
    first_rc = main([*command, "--trials", "4"])
    first = optuna.load_study(study_name="smoke", storage=storage)
    first_trials = first.get_trials()
    first_parent = first.user_attrs[tuning.PARENT_RUNS_ATTR][tracking_uri]
    first_children = {
        run.data.tags["optuna.trial"]: run.data.tags["optuna.state"]
        for run in MlflowClient(tracking_uri).search_runs(
            [MlflowClient(tracking_uri).get_run(first_parent).info.experiment_id],
            filter_string=f"tags.mlflow.parentRunId = '{first_parent}'",
        )
    }
    second_rc = main([*command, "--trials", "6"])
    return {
        "tmp": tmp, "storage": storage, "command": command, "tracking_uri": tracking_uri,
        "overrides": overrides, "rc": (first_rc, second_rc), "first_trials": first_trials,
        "first_parent": first_parent, "first_children": first_children,
        "study": optuna.load_study(study_name="smoke", storage=storage),
    }


def test_first_call_runs_exactly_four_trials_and_records_the_failure(smoke_study):
    assert smoke_study["rc"][0] == 0
    trials = smoke_study["first_trials"]
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]
    states = [t.state for t in trials]
    assert smoke_study["first_children"] == {str(t.number): t.state.name for t in trials}
    assert TrialState.COMPLETE in states
    assert TrialState.RUNNING not in states and TrialState.WAITING not in states
    failed = trials[0]
    assert failed.state == TrialState.FAIL
    assert "hidden_size" in failed.user_attrs["error"]
    # the pruning callback reported every epoch of each completed trial (max_epochs 2)
    for trial in trials:
        if trial.state == TrialState.COMPLETE:
            assert sorted(trial.intermediate_values) == [0, 1]
            assert trial.value == pytest.approx(min(trial.intermediate_values.values()))


def test_a_larger_budget_adds_trials_to_the_same_study_and_a_spent_one_none(smoke_study):
    """--trials is the study's total: 6 after 4 adds 2; the same command again adds none."""
    assert smoke_study["rc"][1] == 0
    study = smoke_study["study"]
    assert sorted(t.number for t in study.trials) == [0, 1, 2, 3, 4, 5]
    assert main([*smoke_study["command"], "--trials", "6"]) == 0
    assert len(optuna.load_study(study_name="smoke", storage=smoke_study["storage"]).trials) == 6
    assert study.user_attrs[tuning.PARENT_RUNS_ATTR] == {
        smoke_study["tracking_uri"]: smoke_study["first_parent"]
    }
    # the first call's trials are kept as they were, not started over
    kept = [(t.number, t.state, t.params, t.value) for t in study.trials[:4]]
    assert kept == [(t.number, t.state, t.params, t.value) for t in smoke_study["first_trials"]]


def test_mlflow_parent_has_one_child_per_trial_with_its_state(smoke_study):
    study = smoke_study["study"]
    client = MlflowClient(smoke_study["tracking_uri"])
    parent = client.get_run(smoke_study["first_parent"])
    assert parent.data.tags["case"] == "linear" and parent.data.tags["model"] == "mcgru"
    assert parent.data.tags["optuna.study"] == "smoke"
    assert parent.data.tags["optuna.storage"] == smoke_study["storage"]
    # the UI's descriptions: the study's parent run and every trial's run
    assert parent.data.tags[descriptions.RUN_TYPE_TAG] == "study"
    assert parent.data.tags[descriptions.NOTE_TAG].startswith("**Optuna study `smoke`**: tunes mcgru on case linear")
    assert "minimize `val/loss`" in parent.data.tags[descriptions.NOTE_TAG]
    children = client.search_runs(
        [parent.info.experiment_id],
        filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'",
    )
    by_trial = {int(run.data.tags["optuna.trial"]): run for run in children}
    assert sorted(by_trial) == [0, 1, 2, 3, 4, 5]
    status = {"COMPLETE": "FINISHED", "PRUNED": "KILLED", "FAIL": "FAILED"}
    for trial in study.trials:
        run = by_trial[trial.number]
        assert run.data.tags["optuna.state"] == trial.state.name
        assert run.info.status == status[trial.state.name]
        assert run.data.tags[descriptions.RUN_TYPE_TAG] == "train"
        note = run.data.tags[descriptions.NOTE_TAG]
        if trial.number == 0:  # failed in its config, before `train` opened a run
            assert note == ("Trial 0 of study `smoke`: it ended (FAIL) before its training opened a "
                            "run (the reason: tag `optuna.error`).")
        else:
            assert "**mcgru** trained on case **linear**" in note
            assert f"Child of run `{parent.info.run_id}`" in note
        if trial.state == TrialState.COMPLETE:
            assert run.data.metrics["optuna.value"] == pytest.approx(trial.value)
            assert len(client.get_metric_history(run.info.run_id, "val/loss")) == 2
    assert "hidden_size" in by_trial[0].data.tags["optuna.error"]
    assert by_trial[0].data.params["model.hidden_size"] == "0"
    with_checkpoint = [
        number for number, run in by_trial.items()
        if client.list_artifacts(run.info.run_id, "checkpoint")
    ]
    assert with_checkpoint == [study.best_trial.number]
    plots = {a.path for a in client.list_artifacts(parent.info.run_id, "plots")}
    assert "plots/optimization_history.png" in plots
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    if len({tuple(sorted(t.params.items())) for t in complete}) >= 2:  # two that differ
        assert {"plots/param_importances.png", "plots/parallel_coordinate.png"} <= plots


def test_tuned_yaml_holds_the_best_trial_and_train_accepts_it(smoke_study):
    study = smoke_study["study"]
    path = Path(smoke_study["tmp"]) / "tuned" / "linear-mcgru.yaml"
    text = path.read_text()
    assert text.startswith("# Tuned by `mcgru tune`: study 'smoke'")
    tuned = yaml.safe_load(text)
    assert flatten(tuned) == study.best_trial.params
    overrides = [*smoke_study["overrides"], *(f"{k}={v}" for k, v in flatten(tuned).items())]
    config = training.load_config("linear", "mcgru", "smoke", overrides)
    assert config.model.hidden_size == study.best_trial.params["model.hidden_size"]
    metrics = training.train(config, log_checkpoint=False)
    assert metrics["val/loss"] > 0


def test_summary_prints_the_best_trials_without_running_any(smoke_study, capsys):
    assert main([*smoke_study["command"], "--summary", "--top", "3"]) == 0
    out = capsys.readouterr().out
    best = smoke_study["study"].best_trial
    lines = out.splitlines()
    assert "6 trials" in lines[0] and "hidden_size" in lines[1] and "num_layers" in lines[1]
    assert lines[2].split()[:2] == [str(best.number), "COMPLETE"]
    assert len(lines) == 2 + 3
    assert len(optuna.load_study(study_name="smoke", storage=smoke_study["storage"]).trials) == 6


def test_default_search_space_covers_every_model():
    for model in MODELS:
        space = tuning.load_search_space(model)
        hidden, layers = space.parameters["model.hidden_size"], space.parameters["model.num_layers"]
        assert (hidden.low, hidden.high, layers.low, layers.high) == (16, 256, 1, 4)
        assert space.metric == "val/loss" and space.direction == "minimize"


def test_worker_seeds_are_reproducible_and_distinct_per_worker_call_and_process():
    first, resumed = tuning.worker_seeds(42, 0, 3), tuning.worker_seeds(42, 4, 3)
    other_machine = tuning.worker_seeds(42, 0, 3, process=12345)
    assert first == tuning.worker_seeds(42, 0, 3)
    assert len(set(first) | set(resumed) | set(other_machine)) == 9


def test_bad_input_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="valid: .*mcgru"):
        tuning.load_search_space("transformer")
    bad = tmp_path / "bad.yaml"
    bad.write_text("models:\n  mcgru:\n    parameters:\n      model.hidden_size: {type: int, low: 9}\n")
    with pytest.raises(ValueError, match="model.hidden_size"):
        tuning.load_search_space("mcgru", bad)
    bad.write_text("models:\n  mcgru:\n    parameters:\n      model.width: {type: int, low: 1, high: 2}\n")
    storage = f"sqlite:///{tmp_path}/optuna.db"
    with pytest.raises(ValueError, match="model.width"):
        tuning.tune("linear", "mcgru", n_trials=1, preset="smoke", storage=storage,
                    search_space=bad)
    with pytest.raises(ValueError, match="one device"):
        tuning.tune("linear", "mcgru", n_trials=1, preset="smoke", storage=storage,
                    overrides=["trainer.devices=2"])
    with pytest.raises(ValueError, match="without quotes"):
        tuning.tune("linear", "mcgru", n_trials=1, preset="smoke", storage=storage,
                    study_name="it's")
    with pytest.raises(ValueError, match="n_trials"):
        tuning.tune("linear", "mcgru", n_trials=0, storage=storage)
    with pytest.raises(ValueError, match="no study 'nope'"):
        tuning.summary_table("nope", storage)
