"""Optuna studies: a real 4-trial smoke study with 2 worker processes, its budget raised to 6
once; a failing trial recorded with its reason; the MLflow parent/child runs; the tuned YAML
that train accepts; a study with a time budget (2 workers), continued by a second command.
(Several processes on one PostgreSQL study: tests/test_cluster_optuna.py.)"""

from __future__ import annotations

import contextlib
import datetime
import io
import time
from pathlib import Path

import optuna
import pandas as pd
import pytest
import yaml
from mlflow import MlflowClient
from optuna.trial import TrialState
from servers import make_command

from mcgru import training, tuning
from mcgru.cli import main
from mcgru.config import flatten
from mcgru.models import MODELS
from mcgru.tracking import descriptions
from mcgru.tuning.objective import trial_max_time
from mcgru.tuning.results import state_counts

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


def study_command(tmp: Path, workers: int = 2) -> tuple[list[str], str, str, list[str]]:
    """`mcgru tune` of the smoke study "smoke" in `tmp` (TEST_SPACE) without a budget; returns
    the command, the storage URL, the tracking URI and the config overrides."""
    space = tmp / "space.yaml"
    space.write_text(TEST_SPACE)
    storage = f"sqlite:///{tmp}/optuna.db"
    tracking_uri = f"sqlite:///{tmp}/mlruns/mlflow.db"
    overrides = [f"tracking.tracking_uri={tracking_uri}", f"data.data_dir={tmp / 'data'}"]
    command = [
        "tune", "linear", "--model", "mcgru", "--preset", "smoke", "--workers", str(workers),
        "--storage", storage, "--study", "smoke", "--search-space", str(space),
        "--tuned-dir", str(tmp / "tuned"), *(f"--set={o}" for o in overrides),
    ]
    return command, storage, tracking_uri, overrides


@pytest.fixture(scope="module")
def smoke_study(tmp_path_factory):
    """A study of 4 trials by 2 workers, the first one enqueued with an impossible size (it
    counts in the 4); then the same command with --trials 6. Returns what the tests inspect."""
    tmp = tmp_path_factory.mktemp("tune")
    command, storage, tracking_uri, overrides = study_command(tmp)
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
        importances = {k.removeprefix("optuna.importance."): v for k, v in parent.data.metrics.items()
                       if k.startswith("optuna.importance.")}
        assert set(importances) == {"model.hidden_size", "model.num_layers"}
        assert sum(importances.values()) == pytest.approx(1.0)
    # the history as data, and what the trials trained on
    history = pd.read_csv(client.download_artifacts(parent.info.run_id, "trials.csv", str(smoke_study["tmp"])))
    assert list(history["number"]) == [t.number for t in study.trials]
    assert list(history["state"]) == [t.state.name for t in study.trials]
    assert list(history["epochs"]) == [len(t.intermediate_values) for t in study.trials]
    assert parent.data.tags["optuna.fidelity"].startswith("preset smoke (")
    assert parent.data.tags["optuna.fidelity"].endswith("samples), 2 epochs, median pruner after 0 epochs")


def test_tuned_yaml_holds_the_best_trial_and_train_accepts_it(smoke_study, monkeypatch):
    study = smoke_study["study"]
    path = Path(smoke_study["tmp"]) / "tuned" / "linear-mcgru-smoke.yaml"  # named by the study's preset
    text = path.read_text()
    assert text.startswith("# Tuned by `mcgru tune`: study 'smoke'")
    assert "# case linear, model mcgru, preset smoke\n# trials trained on: preset smoke (" in text
    assert "# budget: --trials 6\n" in text
    assert ("# `mcgru train linear --model mcgru --preset smoke --tuned` (make train PRESET=smoke TUNED=1) "
            "applies it") in text
    tuned = yaml.safe_load(text)
    assert flatten(tuned) == study.best_trial.params
    monkeypatch.setenv("MCGRU_HOME", str(smoke_study["tmp"]))  # --tuned reads <home>/tuned/
    config = training.load_config("linear", "mcgru", "smoke", smoke_study["overrides"], tuned=True)
    assert {key: config.flat()[key] for key in study.best_trial.params} == study.best_trial.params
    metrics = training.train(config, log_checkpoint=False)
    assert metrics["val/loss"] > 0


@pytest.mark.parametrize("variables, tuned", [
    ({}, "--preset paper --tuned quick"),              # the README's `make train CASE=column TUNED=1`
    ({"PRESET": "quick"}, "--preset quick --tuned quick"),
    ({"PRESET": "paper"}, "--preset paper --tuned paper"),
])
def test_make_train_tuned_reads_the_study_that_make_tune_writes(variables, tuned):
    """`make train TUNED=1` applies the tuned file of the study that `make tune` with the same
    variables runs, whose trials train on the quick preset unless PRESET is given."""
    study_preset = make_command("tune", CASE="column", **variables).split("--preset ")[1].split()[0]
    train = " ".join(make_command("train", CASE="column", TUNED="1", **variables).split())
    assert tuned in train and tuned.endswith(f"--tuned {study_preset}")
    assert "--tuned smoke" in " ".join(make_command("train", CASE="column", TUNED="smoke", **variables).split())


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
        assert (hidden.low, hidden.high, layers.low, layers.high) == (32, 128, 1, 3)  # what a CPU affords
        assert space.metric == "val/loss" and space.direction == "minimize"
        # every case's recipe lies in it: a new study's first trial is that recipe
        for case in ("linear", "bouc_wen", "column"):
            config = training.load_config(case, model, "paper")
            assert tuning.baseline_params(config, space) == {key: config.flat()[key] for key in space.parameters}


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


# s: here spawned workers take ~30 s to start their first trial, smoke trials ~3-10 s
TIMEOUT_S, SECOND_TIMEOUT_S, MIN_TRIAL_S = 35, 20, 5


def _timed_call(command: list[str]) -> dict:
    """Run `command`; its exit code, printout and start and end (Unix time, s)."""
    printed = io.StringIO()
    started = time.time()
    with contextlib.redirect_stdout(printed):
        rc = main(command)
    return {"rc": rc, "out": printed.getvalue(), "started": started, "ended": time.time()}


def _deadline(attrs: dict) -> datetime.datetime:
    """The deadline in a study's user attributes."""
    return datetime.datetime.fromisoformat(attrs[tuning.DEADLINE_ATTR])


@pytest.fixture(scope="module")
def timed_study(tmp_path_factory):
    """A study with a time budget only: 2 workers for TIMEOUT_S, then the same command on one
    worker with a new budget of SECOND_TIMEOUT_S. Returns what the tests inspect."""
    tmp = tmp_path_factory.mktemp("timed")
    command, storage, tracking_uri, _ = study_command(tmp)
    budget = ["--min-trial-time", str(MIN_TRIAL_S)]
    first = _timed_call([*command, "--timeout", str(TIMEOUT_S), *budget])
    client = MlflowClient(tracking_uri)
    study = optuna.load_study(study_name="smoke", storage=storage)
    first.update(trials=study.get_trials(), attrs=dict(study.user_attrs))
    parent = client.get_run(first["attrs"][tuning.PARENT_RUNS_ATTR][tracking_uri])
    first["parent_tags"] = parent.data.tags
    first["children"] = {
        int(run.data.tags["optuna.trial"]): run for run in client.search_runs(
            [parent.info.experiment_id], filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'")
    }
    tuned = tmp / "tuned" / "linear-mcgru-smoke.yaml"
    first["tuned"] = tuned.read_text() if tuned.is_file() else None  # none: no trial completed
    second = _timed_call([*study_command(tmp, workers=1)[0], "--timeout", str(SECOND_TIMEOUT_S), *budget])
    study = optuna.load_study(study_name="smoke", storage=storage)
    second.update(study=study, attrs=dict(study.user_attrs))
    return {"tmp": tmp, "tracking_uri": tracking_uri, "first": first, "second": second}


def test_a_time_budget_stops_two_workers_at_the_deadline_counting_each_trial_once(timed_study):
    first, by_trial = timed_study["first"], timed_study["first"]["children"]
    assert first["rc"] == 0
    trials, attrs, deadline = first["trials"], first["attrs"], _deadline(first["attrs"])
    assert deadline.timestamp() == pytest.approx(first["started"] + TIMEOUT_S, abs=2)
    assert attrs["timeout_s"] == TIMEOUT_S
    assert f"a new budget of {TIMEOUT_S} s" in first["out"]
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both workers ran trials
    # a new study's first trial is the config's own values (smoke: hidden 8, 1 layer)
    assert trials[0].params == {"model.hidden_size": 8, "model.num_layers": 1}
    assert trials[0].user_attrs["baseline"] is True
    assert all(t.state in (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL) for t in trials)
    longest = max(t.duration.total_seconds() for t in trials)
    assert first["ended"] <= deadline.timestamp() + longest + 15  # + the call's closing work
    assert sorted(by_trial) == [t.number for t in trials]  # one MLflow child per trial
    tags = first["parent_tags"]
    assert tags["optuna.n_trials"] == str(len(trials))
    assert (tags["optuna.timeout_s"], tags["optuna.deadline"], tags["optuna.stopped_by"]) == (
        str(TIMEOUT_S), deadline.isoformat(), "time")
    assert tags["optuna.max_trials"] == "none"
    for trial in trials:
        start = trial.datetime_start.astimezone(datetime.timezone.utc)  # Optuna's: local time
        assert start <= deadline - datetime.timedelta(seconds=MIN_TRIAL_S - 1)
        days, hours, minutes, seconds = map(int, by_trial[trial.number].data.params["trainer.max_time"].split(":"))
        assert ((days * 24 + hours) * 60 + minutes) * 60 + seconds <= (deadline - start).total_seconds()
    counts = state_counts(trials)
    assert (f"trials: {len(trials)} run ({len(trials)} during this call), {counts.get('COMPLETE', 0)} "
            f"complete, {counts.get('PRUNED', 0)} pruned, {counts.get('FAIL', 0)} failed; stopped by "
            f"the time budget (--timeout) (deadline {deadline.isoformat()})") in first["out"]


def test_a_second_timed_command_continues_the_study_and_rewrites_the_tuned_file(timed_study):
    first, second = timed_study["first"], timed_study["second"]
    assert second["rc"] == 0
    before, study, deadline = first["trials"], second["study"], _deadline(second["attrs"])
    assert deadline.timestamp() == pytest.approx(second["started"] + SECOND_TIMEOUT_S, abs=2)
    kept = [(t.number, t.state, t.params, t.value) for t in study.trials[:len(before)]]
    assert kept == [(t.number, t.state, t.params, t.value) for t in before]
    added = study.trials[len(before):]
    assert added and [t.number for t in added] == list(range(len(before), len(study.trials)))
    assert all(t.datetime_start.astimezone(datetime.timezone.utc) <= deadline for t in added)
    text = (Path(timed_study["tmp"]) / "tuned" / "linear-mcgru-smoke.yaml").read_text()
    assert text != first["tuned"]
    assert f"best of {len(study.trials)} trials: trial {study.best_trial.number}," in text
    assert flatten(yaml.safe_load(text)) == study.best_trial.params


@pytest.mark.filterwarnings("ignore:Heartbeat of storage")  # trials asked outside Study.optimize
def test_the_deadline_is_shared_until_it_passes_and_stops_trial_creation(tmp_path):
    url = f"sqlite:///{tmp_path}/optuna.db"
    study = optuna.create_study(study_name="s", storage=tuning.open_storage(url))
    backend = tuning.open_storage(url)
    study_id = backend.get_study_id_from_name("s")
    made = tuning.share_deadline(backend, study_id, 3.0, min_trial_s=1.0)
    joined = tuning.share_deadline(backend, study_id, 100.0, min_trial_s=1.0)
    assert not made.joined and joined.joined and (joined.deadline, joined.timeout_s) == (made.deadline, 3.0)
    limited = optuna.load_study(study_name="s", storage=tuning.open_storage(
        url, deadline=made.deadline, min_trial_s=1.0))
    limited.ask()  # about 3 s left
    time.sleep(max(0.0, made.deadline - 1.0 - time.time()) + 0.1)
    with pytest.raises(tuning.TrialBudgetSpent, match="time budget is spent"):
        limited.ask()
    renewed = tuning.share_deadline(backend, study_id, 100.0, min_trial_s=1.0)
    assert not renewed.joined and renewed.deadline > made.deadline + 90
    assert _deadline(optuna.load_study(study_name="s", storage=url).user_attrs).timestamp() == (
        pytest.approx(renewed.deadline))
    assert len(study.trials) == 1


def test_trial_max_time_is_the_smaller_of_the_time_left_and_the_configs():
    assert trial_max_time(None, 75.9) == "00:00:01:15"
    assert trial_max_time(None, 2 * 86400 + 3661) == "02:01:01:01"
    assert trial_max_time("00:00:00:30", 75) == "00:00:00:30"
    assert trial_max_time("00:02:00:00", 3600) == "00:01:00:00"
    assert trial_max_time(None, -5) == "00:00:00:00"


@pytest.mark.parametrize("budget, flag", [
    (["--timeout", "0"], "--timeout"), (["--timeout", "abc"], "--timeout"), ([], "--trials"),
])
def test_a_bad_or_missing_budget_is_refused_in_one_line_before_the_storage_exists(
        tmp_path, capsys, budget, flag):
    command, *_ = study_command(tmp_path)
    assert main([*command, *budget]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("mcgru tune: error:") and flag in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["space.yaml"]
