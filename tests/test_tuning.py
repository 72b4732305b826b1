"""Optuna studies: a real successive-halving smoke study (2 worker processes, rungs 4 x 1 epoch,
3 x 2, 3 at the target's 3 epochs): its winner and the default at the target, the promotions,
the rank transfer against scipy, the MLflow parent/child runs, the tuned YAML that train accepts
(and the default-wins message); a bad ladder refused in one line; a study with a time budget,
continued by a second command. (Several processes on one PostgreSQL study:
tests/test_cluster_optuna.py.)"""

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
from scipy import stats
from servers import make_command

from mcgru import training, tuning
from mcgru.cli import main
from mcgru.config import TUNED_DEFAULT_WINS, flatten
from mcgru.models import MODELS
from mcgru.tracking import descriptions
from mcgru.tuning.plots import log_history
from mcgru.tuning.results import state_counts, write_tuned_config
from mcgru.tuning.space import check_ladder

TEST_SPACE = """
defaults:
  objective: {metric: val/loss, direction: minimize}
  sampler: {seed: 7, n_startup_trials: 2}
  parameters:
    model.hidden_size: {type: int, low: 4, high: 12}
    model.num_layers: {type: int, low: 1, high: 2}
models:
  mcgru: {}
"""
RUNGS = ["4x1", "3x2", "3"]  # the target: smoke's schedule stretched to 3 epochs (--set below)
EPOCHS = (1, 2, 3)


def study_command(tmp: Path, workers: int = 2) -> tuple[list[str], str, str, list[str]]:
    """`mcgru tune` of the smoke study "smoke" in `tmp` (TEST_SPACE) without a ladder or budget;
    returns the command, the storage URL, the tracking URI and the config overrides."""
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
    """The ladder RUNGS run by 2 workers, then the same command again (a finished ladder: it runs
    nothing). Returns what the tests inspect."""
    tmp = tmp_path_factory.mktemp("tune")
    command, storage, tracking_uri, overrides = study_command(tmp)
    command = [*command, "--set=trainer.max_epochs=3", "--rungs", *RUNGS]
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        first_rc = main(command)
    study = optuna.load_study(study_name="smoke", storage=storage)
    n_first = len(study.trials)
    second_rc = main(command)
    study = optuna.load_study(study_name="smoke", storage=storage)
    client = MlflowClient(tracking_uri)
    parent = client.get_run(study.user_attrs[tuning.PARENT_RUNS_ATTR][tracking_uri])
    children = {int(run.data.tags["optuna.trial"]): run for run in client.search_runs(
        [parent.info.experiment_id], filter_string=f"tags.mlflow.parentRunId = '{parent.info.run_id}'")}
    return {
        "tmp": tmp, "storage": storage, "command": command, "tracking_uri": tracking_uri,
        "overrides": [*overrides, "trainer.max_epochs=3"], "rc": (first_rc, second_rc), "out": printed.getvalue(),
        "n_first": n_first, "study": study, "client": client, "parent": parent, "children": children,
    }


def _by_rung(study, rung: int) -> dict[int, optuna.trial.FrozenTrial]:
    """config -> its trial at `rung`."""
    return {t.user_attrs["config"]: t for t in study.trials if t.user_attrs["rung"] == rung}


def test_the_ladder_trains_its_counts_promotes_the_best_and_a_second_call_runs_nothing(smoke_study):
    study = smoke_study["study"]
    assert smoke_study["rc"] == (0, 0)
    assert len(study.trials) == smoke_study["n_first"] == 4 + 3 + 3
    assert all(t.state == TrialState.COMPLETE for t in study.trials)
    rungs = [_by_rung(study, rung) for rung in range(3)]
    assert [len(r) for r in rungs] == [4, 3, 3]
    for lower, upper in zip(rungs, rungs[1:]):  # the best of the rung below by validation, and the default
        ranked = sorted((t.value, c) for c, t in lower.items() if c != 0)
        assert set(upper) == {0, *(c for _, c in ranked[:len(upper) - 1])}
        assert all(upper[c].params == lower[c].params for c in upper)
    for trial in study.trials:  # each rung a training of its own epochs, from scratch
        run = smoke_study["children"][trial.number]
        epochs = EPOCHS[trial.user_attrs["rung"]]
        assert run.data.params["trainer.max_epochs"] == str(epochs)
        assert (run.data.tags["optuna.rung"], run.data.tags["optuna.epochs"]) == (
            str(trial.user_attrs["rung"]), str(epochs))
        assert len(smoke_study["client"].get_metric_history(run.info.run_id, "val/loss")) == epochs
        assert run.data.metrics["optuna.value"] == pytest.approx(trial.value)
    out = smoke_study["out"]
    assert out.startswith("plan: successive halving of mcgru on linear, preset smoke, 2 worker(s) x 1 device(s)")
    assert "  rung 2:   3 configuration(s) x    3 epochs (the target's schedule)\n  19 epochs in all" in out
    assert "stopped by the end of its rung ladder" in out


def test_the_winner_was_trained_and_scored_on_validation_at_the_target_rung(smoke_study):
    study, parent = smoke_study["study"], smoke_study["parent"]
    target = _by_rung(study, 2)
    winner = min(target.values(), key=lambda t: t.value)
    assert parent.data.metrics["optuna.best_target_val_loss"] == pytest.approx(winner.value)
    assert parent.data.tags["optuna.best_trial"] == str(winner.number)
    assert parent.data.tags["optuna.best_config"] == str(winner.user_attrs["config"])
    history = smoke_study["client"].get_metric_history(smoke_study["children"][winner.number].info.run_id, "val/loss")
    assert winner.value == pytest.approx(min(m.value for m in history))  # its best validation, 3 epochs
    assert len(history) == 3
    assert parent.data.tags["optuna.target_preset"] == "smoke"
    assert parent.data.tags["optuna.rungs"] == "4x1 3x2 3x3"
    assert parent.data.tags["optuna.fidelity"].startswith("preset smoke (")
    assert parent.data.tags["optuna.stopped_by"] == "ladder"
    with_checkpoint = [n for n, run in smoke_study["children"].items()
                       if smoke_study["client"].list_artifacts(run.info.run_id, "checkpoint")]
    assert with_checkpoint == [winner.number]


def test_the_default_is_trial_0_and_reaches_the_target(smoke_study):
    study, parent = smoke_study["study"], smoke_study["parent"]
    default = [t for t in study.trials if t.user_attrs["config"] == 0]
    assert [t.user_attrs["rung"] for t in default] == [0, 1, 2] and study.trials[0] is not None
    assert study.trials[0].user_attrs["config"] == 0 and study.trials[0].user_attrs["baseline"] is True
    assert all(t.params == {"model.hidden_size": 8, "model.num_layers": 1} for t in default)  # smoke's own
    assert parent.data.metrics["optuna.default_target_val_loss"] == pytest.approx(default[-1].value)
    wins = min(_by_rung(study, 2).values(), key=lambda t: t.value).user_attrs["config"] == 0
    assert parent.data.tags["optuna.default_wins"] == str(wins).lower()


def test_rank_transfer_is_spearmans_rho_over_the_configurations_at_both_rungs(smoke_study):
    study, metrics = smoke_study["study"], smoke_study["parent"].data.metrics
    target = _by_rung(study, 2)
    for rung in (0, 1):
        lower = _by_rung(study, rung)
        common = sorted(set(lower) & set(target))
        assert len(common) == 3
        rho = stats.spearmanr([lower[c].value for c in common], [target[c].value for c in common]).statistic
        assert metrics[f"optuna.rank_transfer.{rung}"] == pytest.approx(rho)
    assert not [k for k in metrics if k.startswith("optuna.rank_transfer.") and k[-1] not in "01"]


def test_mlflow_parent_has_one_child_per_trial_with_its_state(smoke_study):
    study, parent, client = smoke_study["study"], smoke_study["parent"], smoke_study["client"]
    assert parent.data.tags["case"] == "linear" and parent.data.tags["model"] == "mcgru"
    assert parent.data.tags["optuna.study"] == "smoke"
    assert parent.data.tags["optuna.storage"] == smoke_study["storage"]
    assert parent.data.tags[descriptions.RUN_TYPE_TAG] == "study"
    assert parent.data.tags[descriptions.NOTE_TAG].startswith("**Optuna study `smoke`**: tunes mcgru on case linear")
    by_trial = smoke_study["children"]
    assert sorted(by_trial) == [t.number for t in study.trials]
    for trial in study.trials:
        run = by_trial[trial.number]
        assert (run.data.tags["optuna.state"], run.info.status) == ("COMPLETE", "FINISHED")
        assert f"Child of run `{parent.info.run_id}`" in run.data.tags[descriptions.NOTE_TAG]
    plots = {a.path for a in client.list_artifacts(parent.info.run_id, "plots")}
    assert "plots/optimization_history.png" in plots
    history = pd.read_csv(client.download_artifacts(parent.info.run_id, "trials.csv", str(smoke_study["tmp"])))
    assert list(history["number"]) == [t.number for t in study.trials]
    assert list(history["rung"]) == [t.user_attrs["rung"] for t in study.trials]
    assert list(history["config"]) == [t.user_attrs["config"] for t in study.trials]


def test_tuned_yaml_holds_the_winner_and_train_accepts_it(smoke_study, monkeypatch):
    study = smoke_study["study"]
    winner = min(_by_rung(study, 2).values(), key=lambda t: t.value)
    path = Path(smoke_study["tmp"]) / "tuned" / "linear-mcgru-smoke.yaml"  # named by the study's preset
    text = path.read_text()
    verdict = TUNED_DEFAULT_WINS if winner.user_attrs["config"] == 0 else "# Beats the default at the target"
    assert text.startswith(verdict)
    assert "# Tuned by `mcgru tune`: study 'smoke'" in text
    assert "# budget: rungs 4x1 3x2 3x3\n" in text
    assert f"at the target: trial {winner.number} (configuration {winner.user_attrs['config']})" in text
    assert flatten(yaml.safe_load(text)) == winner.params
    monkeypatch.setenv("MCGRU_HOME", str(smoke_study["tmp"]))  # --tuned reads <home>/tuned/
    config = training.load_config("linear", "mcgru", "smoke", smoke_study["overrides"], tuned=True)
    assert {key: config.flat()[key] for key in winner.params} == winner.params
    metrics = training.train(config, log_checkpoint=False)
    assert metrics["val/loss"] > 0


def test_when_the_default_wins_the_tuned_file_keeps_it_and_train_says_so(smoke_study, tmp_path, monkeypatch,
                                                                        capsys):
    study = smoke_study["study"]
    target = _by_rung(study, 2)
    other = next(t for c, t in target.items() if c != 0)
    monkeypatch.setenv("MCGRU_HOME", str(tmp_path))
    path = tmp_path / "tuned" / "linear-mcgru-smoke.yaml"
    write_tuned_config(study, target[0], target[0], path, smoke_study["storage"])
    assert path.read_text().startswith(f"{TUNED_DEFAULT_WINS} (val/loss {target[0].value:.6g})")
    assert flatten(yaml.safe_load(path.read_text())) == {"model.hidden_size": 8, "model.num_layers": 1}
    assert main(["train", "linear", "--preset", "smoke", "--tuned", "--print-config"]) == 0
    printed = capsys.readouterr()
    assert "the study's default beat every tuned configuration at its target" in printed.err
    assert "training the default" in printed.err
    assert yaml.safe_load(printed.out)["model"]["hidden_size"] == 8
    write_tuned_config(study, other, target[0], path, smoke_study["storage"])  # a winner: no message
    assert path.read_text().startswith(f"# Beats the default at the target: val/loss {other.value:.6g} "
                                       f"against the default's {target[0].value:.6g}.")
    assert main(["train", "linear", "--preset", "smoke", "--tuned", "--print-config"]) == 0
    assert "default" not in capsys.readouterr().err


@pytest.mark.parametrize("variables, tuned", [
    ({}, "--preset paper --tuned paper"),              # `make tune CASE=column` studies the paper preset
    ({"PRESET": "quick"}, "--preset quick --tuned quick"),
])
def test_make_train_tuned_reads_the_study_that_make_tune_writes(variables, tuned):
    """`make train TUNED=1` applies the tuned file of the study that `make tune` with the same
    variables runs, whose target is PRESET (the paper's by default)."""
    study_preset = make_command("tune", CASE="column", **variables).split("--preset ")[1].split()[0]
    train = " ".join(make_command("train", CASE="column", TUNED="1", **variables).split())
    assert tuned in train and tuned.endswith(f"--tuned {study_preset}")
    assert "--tuned smoke" in " ".join(make_command("train", CASE="column", TUNED="smoke", **variables).split())
    assert "--rungs 8x5 4x15 3" in make_command("tune", CASE="column", RUNGS="8x5 4x15 3")


def test_summary_prints_the_best_trials_without_running_any(smoke_study, capsys):
    assert main([*smoke_study["command"], "--summary", "--top", "3"]) == 0
    lines = capsys.readouterr().out.splitlines()
    winner = min(_by_rung(smoke_study["study"], 2).values(), key=lambda t: t.value)
    assert "10 trials" in lines[0] and "rung" in lines[1] and "hidden_size" in lines[1]
    assert lines[2].split()[:3] == [str(winner.number), "COMPLETE", "2"]
    assert len(lines) == 2 + 3


def test_default_search_space_covers_every_model_and_each_cases_ladder_reaches_the_paper_schedule():
    for model in MODELS:
        for case in ("linear", "bouc_wen", "column", "frame"):
            space = tuning.load_search_space(model, case=case)
            assert space.metric == "val/loss" and space.direction == "minimize"
            config = training.load_config(case, model, "paper")
            # every case's recipe lies in it: a new study's first trial is that recipe
            assert tuning.baseline_params(config, space) == {key: config.flat()[key] for key in space.parameters}
            check_ladder(space.rungs, config.trainer.max_epochs, config.trainer.check_val_every_n_epoch)
            assert space.rungs[-1].configs >= 3 and space.epoch_s > 0  # the default and 2 others at the target
    column = tuning.load_search_space("mcgru", case="column")
    assert [(r.configs, r.epochs) for r in column.rungs] == [(8, 3), (4, 10), (3, None)]
    assert column.parameters["model.hidden_size"].high == 64  # no finalist costs more than the default


def test_worker_seeds_are_reproducible_and_distinct_per_worker_call_and_process():
    first, resumed = tuning.worker_seeds(42, 0, 3), tuning.worker_seeds(42, 4, 3)
    other_machine = tuning.worker_seeds(42, 0, 3, process=12345)
    assert first == tuning.worker_seeds(42, 0, 3)
    assert len(set(first) | set(resumed) | set(other_machine)) == 9


@pytest.mark.parametrize("rungs, says", [
    (["3x5", "2"], "epochs must grow rung by rung up to the target's 2"),      # smoke trains 2 epochs
    (["3x1", "4"], "must be >= 1 and not grow, got [3, 4]"),
    (["3x1", "2x5"], "the last rung is the target, 2 epochs"),
    (["3y1", "2"], "give CONFIGSxEPOCHS"),
    (["0x1", "0"], "must be >= 1"),
])
def test_a_bad_rung_ladder_is_refused_in_one_line_before_any_training(tmp_path, capsys, rungs, says):
    command, *_ = study_command(tmp_path)
    assert main([*command, "--rungs", *rungs]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("mcgru tune: error: rung") and says in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["space.yaml"]  # no storage, data or store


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
        tuning.tune("linear", "mcgru", preset="smoke", storage=storage, search_space=bad)
    bad.write_text("models:\n  mcgru:\n    parameters:\n      model.hidden_size: {type: int, low: 16, high: 32}\n")
    with pytest.raises(ValueError, match="the default .trial 0. must be one of its configurations"):
        tuning.tune("linear", "mcgru", preset="smoke", storage=storage, search_space=bad)
    bad.write_text(TEST_SPACE)  # a good space now
    with pytest.raises(ValueError, match="--devices"):
        tuning.tune("linear", "mcgru", preset="smoke", storage=storage, search_space=bad, devices=1,
                    overrides=["trainer.devices=2"])
    with pytest.raises(ValueError, match="without quotes"):
        tuning.tune("linear", "mcgru", preset="smoke", storage=storage, search_space=bad, devices=1,
                    study_name="it's")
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
    """A study whose rung 0 (40 configurations) outlasts its time budget: 2 workers for TIMEOUT_S,
    then the same command on one worker with a new budget of SECOND_TIMEOUT_S. Returns what the
    tests inspect."""
    tmp = tmp_path_factory.mktemp("timed")
    command, storage, tracking_uri, _ = study_command(tmp)
    budget = ["--min-trial-time", str(MIN_TRIAL_S), "--rungs", "40x1", "2"]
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
    assert [t.user_attrs["rung"] for t in trials[:2]] == [0, 1]  # the default at the target, queued first
    assert all(t.state in (TrialState.COMPLETE, TrialState.FAIL) for t in trials)
    assert [t.number for t in trials if t.user_attrs["rung"] == 1] == [1]  # rung 0 never filled: no promotion
    longest = max(t.duration.total_seconds() for t in trials)
    assert first["ended"] <= deadline.timestamp() + longest + 15  # + the call's closing work
    assert sorted(by_trial) == [t.number for t in trials]  # one MLflow child per trial
    tags = first["parent_tags"]
    assert tags["optuna.n_trials"] == str(len(trials))
    assert (tags["optuna.timeout_s"], tags["optuna.deadline"], tags["optuna.stopped_by"]) == (
        str(TIMEOUT_S), deadline.isoformat(), "time")
    for trial in trials:  # none started past the deadline; each ran its rung's epochs
        start = trial.datetime_start.astimezone(datetime.timezone.utc)  # Optuna's: local time
        assert start <= deadline - datetime.timedelta(seconds=MIN_TRIAL_S - 1)
        assert by_trial[trial.number].data.params["trainer.max_epochs"] == str((1, 2)[trial.user_attrs["rung"]])
    counts = state_counts(trials)
    assert (f"trainings: {len(trials)} run ({len(trials)} during this call), {counts.get('COMPLETE', 0)} "
            f"complete, {counts.get('FAIL', 0)} failed; stopped by "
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
    assert text.startswith(TUNED_DEFAULT_WINS)  # the default alone reached the target
    assert f"best of {len(study.trials)} trials at the target: trial 1 (configuration 0)" in text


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


@pytest.mark.parametrize("budget, flag", [
    (["--timeout", "0"], "--timeout"), (["--timeout", "abc"], "--timeout"),
])
def test_a_bad_time_budget_is_refused_in_one_line_before_the_storage_exists(
        tmp_path, capsys, budget, flag):
    command, *_ = study_command(tmp_path)
    assert main([*command, *budget]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("mcgru tune: error:") and flag in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["space.yaml"]


def test_the_history_of_a_study_stopped_with_trials_queued_gives_them_no_duration(tmp_path):
    """A deadline can stop a ladder whose next rung is queued and none of it run: every duration
    is then missing, and trials.csv still says each trial's state, with an empty duration."""
    study = optuna.create_study()
    study.enqueue_trial({"model.hidden_size": 8}, user_attrs={"rung": 1, "config": 0})

    class Client:  # what log_history asks of MlflowClient: one artifact kept
        def log_artifact(self, run_id, path):
            self.table = pd.read_csv(path)

    client = Client()
    log_history(study, client, "run")
    assert client.table["state"].tolist() == ["WAITING"] and client.table["duration"].isna().all()
    assert client.table["rung"].tolist() == [1]
