"""Optuna across machines, on a real PostgreSQL server this module starts (tests/servers.py):
independent `mcgru tune` processes share one study and its ladder (--rungs 5: 5 configurations at
the target); a process killed
mid-trial loses that trial only (FAIL, its MLflow run FAILED) and a restarted one goes on; a
study outlives a crash and restart of its PostgreSQL server; the budget holds when processes
race for the last trials (SQLite and PostgreSQL)."""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
import urllib.parse

import optuna
import pytest
from budget_race import race_for_trials
from mlflow import MlflowClient
from optuna.trial import TrialState
from servers import command_lines, postgres_server, restartable_postgres_server

from mcgru import tuning
from mcgru.data import build_dataset
from mcgru.tuning.results import state_counts

SPACE = """
defaults:
  objective: {metric: val/loss, direction: minimize}
  sampler: {seed: 3, n_startup_trials: 2}
  parameters:
    model.hidden_size: {type: int, low: 4, high: 12}
    model.num_layers: {type: int, low: 1, high: 2}
models:
  mcgru: {}
"""
HEARTBEAT_S = 2  # grace 6 s


@pytest.fixture(scope="module")
def postgres():
    with postgres_server() as url:
        yield url


@pytest.fixture(scope="module")
def restartable():
    """A PostgreSQL server of its own, which the restart tests kill and start again."""
    with restartable_postgres_server() as server:
        yield server


def _env() -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def _kill_leftovers(processes: list[subprocess.Popen]) -> None:
    """Kill and reap the processes of a test that are still running (after a failed assertion)."""
    for process in processes:
        if process.poll() is None:
            process.kill()
            process.wait()


def _trials(storage, name: str) -> list[optuna.trial.FrozenTrial]:
    """The trials of study ``name`` in ``storage`` (a URL, or one storage reused while polling:
    each URL opens an engine and its connections, and a poll every 0.2 s ran PostgreSQL out of
    its 100 clients on a slow machine)."""
    return optuna.load_study(study_name=name, storage=storage).get_trials(deepcopy=False)


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_independent_processes_share_one_budget_and_a_killed_one_loses_its_trial_only(
        postgres, tmp_path):
    """Two `mcgru tune --rungs 5` processes (as on two machines) on one PostgreSQL study; the
    first is SIGKILLed while its trial runs and started again once that trial's heartbeat is
    stale: the study ends with exactly 5 trials, the killed one FAIL, no trial left running."""
    space = tmp_path / "space.yaml"
    space.write_text(SPACE)
    tracking_uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    build_dataset("linear", "smoke", data_dir=tmp_path / "data", progress=False)
    command = [
        sys.executable, "-m", "mcgru", "tune", "linear", "--model", "mcgru", "--preset", "smoke",
        "--rungs", "5", "--storage", postgres, "--study", "shared", "--search-space", str(space),
        "--tuned-dir", str(tmp_path / "tuned"), "--heartbeat", str(HEARTBEAT_S),
        "--set", f"tracking.tracking_uri={tracking_uri}", "--set", f"data.data_dir={tmp_path / 'data'}",
    ]

    def start(name):
        return subprocess.Popen(command, env=_env(), stdout=open(tmp_path / f"{name}.log", "w"),
                                stderr=subprocess.STDOUT, cwd=tmp_path)

    polled = optuna.storages.RDBStorage(postgres)  # its tables made before the processes start
    first, second = start("first"), start("second")
    processes = [first, second]
    try:
        worker = f"{socket.gethostname()}:{first.pid}"
        deadline = time.monotonic() + 240
        killed = None
        while killed is None:
            assert time.monotonic() < deadline, "the first process never ran a trial"
            assert first.poll() is None, (tmp_path / "first.log").read_text()
            with_first = [t for t in _trials(polled, "shared") if t.user_attrs.get("worker") == worker
                          and t.state == TrialState.RUNNING] if _has_study(polled) else []
            if with_first:
                time.sleep(1.0)  # well inside its training
                first.send_signal(signal.SIGKILL)
                first.wait()
                killed = with_first[0].number
            time.sleep(0.2)
        time.sleep(3 * HEARTBEAT_S + 1)  # the killed trial's heartbeat is now stale
        restarted = start("restarted")
        processes.append(restarted)
        for process, name in ((second, "second"), (restarted, "restarted")):
            assert process.wait(timeout=300) == 0, (tmp_path / f"{name}.log").read_text()
    finally:
        _kill_leftovers(processes)

    trials = _trials(postgres, "shared")
    states = {t.number: t.state.name for t in trials}
    assert sorted(states) == [0, 1, 2, 3, 4]  # exactly the ladder, over all three processes
    assert states[killed] == "FAIL"
    assert {state for n, state in states.items() if n != killed} <= {"COMPLETE"}  # no pruner
    assert len({t.user_attrs["worker"] for t in trials}) >= 2
    # one MLflow parent for the three processes; the killed trial's run FAILED, with the reason
    study = optuna.load_study(study_name="shared", storage=postgres)
    [parent] = study.user_attrs[tuning.PARENT_RUNS_ATTR].values()
    client = MlflowClient(tracking_uri)
    children = {int(r.data.tags["optuna.trial"]): r for r in client.search_runs(
        [client.get_run(parent).info.experiment_id],
        filter_string=f"tags.mlflow.parentRunId = '{parent}'")}
    assert sorted(children) == [0, 1, 2, 3, 4]
    assert children[killed].info.status == "FAILED"
    assert "heartbeat" in children[killed].data.tags["optuna.error"]
    assert all(children[n].info.status == "FINISHED" for n in states if n != killed)
    print(f"\nPostgreSQL study: --rungs 5 requested, {len(trials)} stored, states "
          f"{dict(sorted(state_counts(trials).items()))}, killed trial {killed}")


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_a_study_on_a_credentialed_postgresql_url_leaves_its_password_nowhere(postgres, tmp_path):
    """`mcgru tune --storage postgresql://mcgru:<password>@...` (2 workers, 2 trials, a dataset and
    a store to make, each under its lock): while it runs, the locks' owner records (mode 0600) and
    the command lines of its processes (but its own, as typed) hold no password, escaped or not;
    nor do what it printed and any file it left (store, checkpoints, tuned YAML, dataset)."""
    password = "Pg/s3cret:e2e/tune"  # unescaped, as SQLAlchemy takes it (it reads up to the "@")
    secrets = (password, urllib.parse.quote(password, safe=""))
    space = tmp_path / "space.yaml"
    space.write_text(SPACE)
    log = tmp_path / "tune.log"
    command = [
        sys.executable, "-m", "mcgru", "tune", "linear", "--model", "mcgru", "--preset", "smoke", "--rungs", "2",
        "--workers", "2", "--storage", postgres.replace("mcgru@", f"mcgru:{password}@"), "--study", "credentialed",
        "--search-space", str(space), "--tuned-dir", str(tmp_path / "tuned"),
        "--set", f"tracking.tracking_uri=sqlite:///{tmp_path}/mlruns/mlflow.db",
        "--set", f"data.data_dir={tmp_path / 'data'}",
    ]
    tune = subprocess.Popen(command, env=_env(), stdout=open(log, "w"), stderr=subprocess.STDOUT, cwd=tmp_path)
    records, shown = {}, []
    try:
        while tune.poll() is None:
            for record in tmp_path.rglob("*.owner"):
                with contextlib.suppress(OSError):
                    records[record.name] = (stat.S_IMODE(record.stat().st_mode), record.read_text())
            shown += [line for pid, line in command_lines().items()
                      if pid != tune.pid and any(secret in line for secret in secrets)]
            time.sleep(0.1)
    finally:
        _kill_leftovers([tune])
    assert tune.returncode == 0, log.read_text()
    assert shown == [], shown
    assert records and [name for name, (_, text) in records.items() if any(s in text for s in secrets)] == []
    assert all("mcgru:***@127.0.0.1" in text for _, text in records.values()), records
    assert {mode for mode, _ in records.values()} == {0o600}, records
    files = {str(p.relative_to(tmp_path)): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    holding = [name for name, data in files.items() if any(secret.encode() in data for secret in secrets)]
    assert holding == [], f"the password is in {holding}"
    assert any(name.endswith(".yaml") and name.startswith("tuned") for name in files), sorted(files)
    print(f"\ncredentialed study: {len(files)} files, {len(records)} owner records ({sorted(records)}) searched")


def _has_study(storage, name: str = "shared") -> bool:
    return name in optuna.get_all_study_names(storage)


RESTART_TRIALS = 4
OUTAGE_S = 3 * HEARTBEAT_S + 2  # longer than the grace period: every heartbeat of it is missed


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_a_study_of_two_processes_outlives_a_restart_of_its_postgresql_server(restartable, tmp_path):
    """Two `mcgru tune --rungs 4` processes on one PostgreSQL study; while a trial runs the
    server is SIGKILLed, left down for longer than the heartbeat's grace period, and started
    again on the same data folder and port: the processes wait for it and go on, the trials
    that ran through it complete, and the study ends with exactly 4 trials, none left RUNNING."""
    space = tmp_path / "space.yaml"
    space.write_text(SPACE)
    tracking_uri = f"sqlite:///{tmp_path}/mlruns/mlflow.db"
    build_dataset("linear", "smoke", data_dir=tmp_path / "data", progress=False)
    command = [
        sys.executable, "-m", "mcgru", "tune", "linear", "--model", "mcgru", "--preset", "smoke",
        "--rungs", str(RESTART_TRIALS), "--storage", restartable.url, "--study", "restarted",
        "--search-space", str(space), "--tuned-dir", str(tmp_path / "tuned"),
        "--heartbeat", str(HEARTBEAT_S), "--storage-wait", "120",
        "--set", f"tracking.tracking_uri={tracking_uri}", "--set", f"data.data_dir={tmp_path / 'data'}",
    ]
    logs = {name: tmp_path / f"{name}.log" for name in ("first", "second")}
    polled = tuning.open_storage(restartable.url)  # its tables made before the processes start
    processes = [subprocess.Popen(command, env=_env(), stdout=open(log, "w"), stderr=subprocess.STDOUT,
                                  cwd=tmp_path) for log in logs.values()]
    try:
        deadline = time.monotonic() + 600  # a starved machine takes minutes to start them
        while True:  # until both processes use the study and one of them runs a trial
            assert time.monotonic() < deadline, "no trial ran while both processes used the study"
            for process, log in zip(processes, logs.values()):
                assert process.poll() is None, log.read_text()
            opened = all(" study" in log.read_text() for log in logs.values())  # Optuna's "created" / "Using"
            running = ([t for t in _trials(polled, "restarted") if t.state == TrialState.RUNNING
                        and "worker" in t.user_attrs] if opened else [])
            if running:
                break
            time.sleep(0.2)
        restartable.kill()
        time.sleep(OUTAGE_S)
        restartable.start()
        for process, (name, log) in zip(processes, logs.items()):
            assert process.wait(timeout=600) == 0, log.read_text()
    finally:
        _kill_leftovers(processes)
    trials = _trials(polled, "restarted")

    states = {t.number: t.state.name for t in trials}
    through = sorted(t.number for t in running)
    print(f"\nPostgreSQL restart: 1 restart survived ({OUTAGE_S} s down), --rungs {RESTART_TRIALS} "
          f"requested, {len(trials)} stored, states {dict(sorted(state_counts(trials).items()))}, "
          f"trials running through the restart {through}")
    assert sorted(states) == list(range(RESTART_TRIALS))  # exactly the ladder, none added by a retry
    assert set(states.values()) == {"COMPLETE"}  # no pruner: those running at the crash finished too
    assert len({t.user_attrs["worker"] for t in trials}) == 2
    log_of = {f"{socket.gethostname()}:{process.pid}": log for process, log in zip(processes, logs.values())}
    for worker in {t.user_attrs["worker"] for t in running}:  # it felt the crash and waited for the server
        text = log_of[worker].read_text()
        assert "is unreachable" in text and "is back after" in text, text


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_the_budget_holds_when_processes_race_for_the_last_trials(backend, postgres, tmp_path):
    """Four processes released at once, each creating trials without any training in between:
    together they create exactly the budget, whatever the interleaving."""
    url = f"sqlite:///{tmp_path}/race.db" if backend == "sqlite" else postgres
    name = f"race-{backend}"
    optuna.create_study(study_name=name, storage=tuning.open_storage(url))
    context = multiprocessing.get_context("spawn")
    ready, go, made = context.Barrier(5), context.Event(), context.Queue()
    racers = [context.Process(target=race_for_trials, args=(url, name, 40, ready, go, made)) for _ in range(4)]
    for racer in racers:
        racer.start()
    try:
        ready.wait(timeout=120)
        go.set()
        counts = [made.get(timeout=120) for _ in racers]
    finally:
        for racer in racers:
            racer.join(timeout=30)
            if racer.is_alive():
                racer.kill()
    assert sum(counts) == 40 and len(_trials(url, name)) == 40
    assert sum(c > 0 for c in counts) >= 2  # they did race


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
@pytest.mark.filterwarnings("ignore:Heartbeat of storage is supposed to be used with Study.optimize")
def test_a_storage_call_waits_for_a_restarted_server_and_misses_no_heartbeat_meanwhile(restartable):
    """A call made while the server is down returns once it is back, and a trial whose last
    heartbeat is older than the grace period only because the server was down is not stale."""
    storage = tuning.open_storage(restartable.url, heartbeat_s=3, wait_s=60)  # grace 9 s
    study = optuna.create_study(study_name="waits", storage=storage)
    trial = study.ask()
    storage.record_heartbeat(trial._trial_id)
    restartable.kill()
    restart = threading.Timer(10, restartable.start)  # down longer than the grace period
    restart.start()
    try:
        assert storage._get_stale_trial_ids(study._study_id) == []  # made while the server is down
    finally:
        restart.join()
    study.tell(trial, 1.0)
    assert storage.get_trial(trial._trial_id).state == TrialState.COMPLETE
