"""Commands run side by side, or stopped: real `mcgru` processes on smoke presets.

Three builds of one uncached dataset give one build and two readers of the same file; three
trainings started together against a new MLflow store all finish; the lock of a process that
died is taken over; SIGTERM and Ctrl-C end a training with 143 / 130 after marking its run.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from mcgru.data import cache
from mcgru.platform import locking

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class Command:
    """`python -m mcgru ARGS` in a new process, its stdout and stderr going to files."""

    def __init__(self, folder: Path, name: str, *args: str, **popen):
        self.out, self.err = folder / f"{name}.out", folder / f"{name}.err"
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.process = subprocess.Popen([sys.executable, "-m", "mcgru", *args], stdout=out,
                                            stderr=err, env=ENV, **popen)

    def stdout(self) -> str:
        return self.out.read_text()

    def stderr(self) -> str:
        return self.err.read_text()

    def wait(self, timeout: float = 300) -> int:
        return self.process.wait(timeout)


@pytest.fixture(scope="module")
def smoke_data(tmp_path_factory) -> Path:
    """A data directory holding the linear smoke dataset (built here, in this process)."""
    directory = tmp_path_factory.mktemp("data")
    cache.build_dataset("linear", "smoke", data_dir=directory, progress=False)
    return directory


def wait_until(condition, commands, what: str, timeout: float = 180.0) -> None:
    """Poll `condition()` until true; fail if a command exits first or time runs out."""
    deadline = time.monotonic() + timeout
    while not condition():
        for c in commands:
            if c.process.poll() is not None:
                raise AssertionError(f"{what}: a process exited ({c.process.returncode}) first: {c.stderr()}")
        assert time.monotonic() < deadline, f"{what}: timed out"
        time.sleep(0.1)


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_three_builds_of_one_dataset_give_one_build_and_two_readers(tmp_path, smoke_data):
    """5 times over (side by side, in 5 data directories), 3 `mcgru data` processes start on an
    empty data directory while this test holds the dataset's lock, so that all three surely
    contend for it (without the lock, 2 of 5 such starts crashed or left a file marked complete
    with zeros in it). Released, exactly one builds; the other two wait for it and read the
    same file, which verifies and holds the data of an undisturbed build."""
    reference = cache.build_dataset("linear", "smoke", data_dir=smoke_data)
    with h5py.File(reference) as f:
        expected = {name: f[name][...] for name in ("ground_motions", "structures", "train/responses",
                                                     "val/responses", "test/responses")}
    directories = [tmp_path / f"attempt{attempt}" for attempt in range(5)]
    with contextlib.ExitStack() as held:
        commands = []
        for directory in directories:
            directory.mkdir()
            held.enter_context(locking.exclusive(directory / "linear-smoke.lock", "the test's hold"))
            commands.append([Command(tmp_path, f"{directory.name}-{i}", "data", "linear", "--preset", "smoke",
                                     "--data-dir", str(directory)) for i in range(3)])
        everyone = [(c, f"waiting for the build of linear-smoke in {d} by pid {os.getpid()}")
                    for d, group in zip(directories, commands) for c in group]
        wait_until(lambda: all(waiting in c.stderr() for c, waiting in everyone), [c for c, _ in everyone],
                   "15 builds waiting for their dataset's lock")
    for directory, group in zip(directories, commands):
        path, lock = directory / reference.name, directory / "linear-smoke.lock"
        assert [c.wait() for c in group] == [0, 0, 0]
        assert not any("Traceback" in c.stderr() for c in group)
        first_lines = sorted(c.stdout().splitlines()[0] for c in group)
        assert first_lines == [f"built {path}", f"found {path}", f"found {path}"]
        assert len({"\n".join(c.stdout().splitlines()[1:]) for c in group}) == 1  # the same summary
        assert cache.verify(path) is None
        with h5py.File(path) as f:
            for name, values in expected.items():
                np.testing.assert_array_equal(f[name][...], values)
        assert not path.with_name(path.name + ".parts").exists() and locking.read_owner(lock) is None


def test_lock_of_a_dead_builder_is_taken_over(tmp_path, smoke_data, caplog):
    """A process that dies holding a dataset's lock (SIGKILL) leaves its owner record; the next
    build takes the lock at once, says whose build it takes over, and builds the file."""
    name = cache.build_dataset("linear", "smoke", data_dir=smoke_data).name
    directory = tmp_path / "data"
    directory.mkdir()
    lock = directory / "linear-smoke.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from mcgru.platform import locking\n"
         "with locking.exclusive(sys.argv[1], 'a build'):\n"
         "    print('held', flush=True); time.sleep(600)", str(lock)],
        stdout=subprocess.PIPE, text=True, env=ENV)
    assert holder.stdout.readline().strip() == "held"
    holder.kill()
    holder.wait()
    assert locking.read_owner(lock)["pid"] == holder.pid
    with caplog.at_level(logging.INFO):
        path, built = cache.find_or_build("linear", "smoke", data_dir=directory, progress=False)
    assert built and cache.verify(path) is None
    assert f"taking over the build of {name} from pid {holder.pid}" in caplog.text
    assert "waiting" not in caplog.text and locking.read_owner(lock) is None


def test_the_lock_owner_record_is_private_and_names_the_holder_without_its_credentials(tmp_path, caplog):
    """The holder's command line, a credentialed storage URL in it, is masked in its owner record
    (mode 0600) and in the line of a process that waits for it."""
    secret = "Pg-s3cret/with@chars"
    lock = tmp_path / "linear-smoke.lock"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from mcgru.platform import locking\n"
         "with locking.exclusive(sys.argv[1], 'a build'):\n"
         "    print('held', flush=True); time.sleep(600)", str(lock),
         "--storage", f"postgresql://mcgru:{secret}@db-host/optuna"],
        stdout=subprocess.PIPE, text=True, env=ENV)
    try:
        assert holder.stdout.readline().strip() == "held"
        record = locking.owner_path(lock)
        assert stat.S_IMODE(record.stat().st_mode) == 0o600
        assert secret not in record.read_text()
        assert "postgresql://mcgru:***@db-host/optuna" in locking.read_owner(lock)["command"]
        waiter = threading.Thread(target=_take, args=(lock,), daemon=True)
        waiter.start()
        wait_until(lambda: "waiting for the build" in caplog.text, [], "the waiting line")
    finally:
        holder.kill()
        holder.wait()
    waiter.join(timeout=60)
    assert f"by pid {holder.pid}" in caplog.text and "postgresql://mcgru:***@db-host/optuna" in caplog.text
    assert secret not in caplog.text


def _take(lock: Path) -> None:
    with locking.exclusive(lock, "the build"):
        pass


def _store_args(root: Path, data: Path) -> list[str]:
    return ["--set", f"tracking.tracking_uri=sqlite:///{root}/mlflow.db", "--set", f"data.data_dir={data}"]


def _statuses(root: Path) -> list[str]:
    client = MlflowClient(f"sqlite:///{root}/mlflow.db")
    experiments = [e.experiment_id for e in client.search_experiments()]
    return sorted(r.info.status for r in client.search_runs(experiments))


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_three_trainings_started_together_on_a_new_store_all_finish(tmp_path, smoke_data):
    """3 `mcgru train` at once against an MLflow store that does not exist yet (its table
    migrations raced without the store's lock: 'duplicate column name: step', 2 of 2 tries)."""
    root = tmp_path / "mlruns"
    commands = [Command(tmp_path, f"train{i}", "train", "linear", "--preset", "smoke", "--max-epochs", "1",
                        *_store_args(root, smoke_data)) for i in range(3)]
    codes = [c.wait() for c in commands]
    assert codes == [0, 0, 0], [c.stderr()[-2000:] for c in commands]
    assert _statuses(root) == ["FINISHED"] * 3
    assert sum(c.stderr().count("Creating initial MLflow database tables") for c in commands) == 1


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_sigterm_and_ctrl_c_stop_a_training_with_143_and_130_after_marking_it(tmp_path, smoke_data):
    """A long smoke training gets SIGTERM (or SIGINT, as Ctrl-C sends it) once it has saved an
    epoch: the run is KILLED and the command exits 128 + the signal's number (it exited 0 on
    SIGTERM, 1 on SIGINT)."""
    data = smoke_data
    long = ["train", "linear", "--preset", "smoke", "--max-epochs", "1000", "--set", "trainer.patience=1000"]
    # a job started with & from a non-interactive shell ignores SIGINT: restore the default
    commands = {sig: Command(tmp_path, sig.name, *long, *_store_args(tmp_path / sig.name, data),
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
                for sig in (signal.SIGTERM, signal.SIGINT)}
    for sig, command in commands.items():
        wait_until(lambda: list((tmp_path / sig.name / "checkpoints").glob("*/last.ckpt")), [command],
                   f"{sig.name}: first epoch")
        command.process.send_signal(sig)
    for sig, command in commands.items():
        assert command.wait() == 128 + sig, command.stderr()[-2000:]
        assert _statuses(tmp_path / sig.name) == ["KILLED"]
        assert f"stopped by {sig.name} and marked KILLED" in command.stderr().splitlines()[-1]


@pytest.mark.long  # run by `make test-long` (CI runs it after `make test`)
def test_sigterm_to_every_rank_of_a_ddp_training_stops_all_of_them_with_143(tmp_path, smoke_data):
    """2 DDP processes (gloo, Lightning's ddp: the command runs again for rank 1), both sent
    SIGTERM as a scheduler or `pkill` does (the process group): every rank stops at the same
    step, the run is KILLED, the command exits 143 and no process of the group is left (with
    Lightning's own handler the two ranks hung, each in its own broadcast)."""
    command = Command(tmp_path, "ddp", "train", "linear", "--preset", "smoke", "--devices", "2", "--strategy", "ddp",
                      "--accelerator", "cpu", "--max-epochs", "1000", "--set", "trainer.patience=1000",
                      "--set", "data.batch_size=4", *_store_args(tmp_path, smoke_data), start_new_session=True)
    wait_until(lambda: list((tmp_path / "checkpoints").glob("*/last.ckpt")), [command], "first epoch")
    os.killpg(command.process.pid, signal.SIGTERM)
    assert command.wait(timeout=120) == 143, command.stderr()[-3000:]
    assert _statuses(tmp_path) == ["KILLED"]
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # rank 1 ends at the same step, its teardown just after
        try:
            os.killpg(command.process.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        raise AssertionError("a process of the DDP training is still running 30 s after rank 0 exited")
