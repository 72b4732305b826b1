"""Session-wide test setup."""

import os

# Triton's interpreter (tests/test_fused_scan.py runs the fused CUDA kernels on CPU tensors) must
# be on before triton is first imported: triton.language's own @jit helpers (tl.zeros, ...) are
# decorated at that import, and other packages (lightning, through torch) import triton while
# the test modules are collected. Nothing else in the suite runs Triton code.
os.environ["TRITON_INTERPRET"] = "1"


import atexit  # noqa: E402
import contextlib  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import types  # noqa: E402

import pytest  # noqa: E402

# pytest-xdist (`make test` runs two workers, `-n 2 --dist loadfile`): each worker has a temporary
# folder of its own, so that a test of what a command leaves in $TMPDIR (tests/test_store.py) sees
# only its own worker's files; open to other users like /tmp (the PostgreSQL server of
# tests/servers.py runs as `postgres`); removed when the worker exits
if os.environ.get("PYTEST_XDIST_WORKER"):
    _worker_tmp = tempfile.mkdtemp(prefix=f"xdist-{os.environ['PYTEST_XDIST_WORKER']}-")
    os.chmod(_worker_tmp, 0o1777)
    os.environ["TMPDIR"] = tempfile.tempdir = _worker_tmp
    atexit.register(shutil.rmtree, _worker_tmp, ignore_errors=True)


@contextlib.contextmanager
def _one_torch_thread():
    """Tiny smoke networks run fastest on one thread (and do not oversubscribe shared CPUs)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def one_thread():
    """torch on one thread for a module (``pytestmark = pytest.mark.usefixtures("one_thread")``)."""
    with _one_torch_thread():
        yield


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A folder holding the linear smoke dataset, built once per module (a module may override it)."""
    from mcgru.data import build_dataset

    directory = tmp_path_factory.mktemp("data")
    build_dataset("linear", "smoke", data_dir=directory, progress=False)
    return directory


@pytest.fixture(scope="session")
def comparison(tmp_path_factory):
    """`mcgru compare bouc_wen --preset smoke --models gru lstm mcgru` into a store of its own,
    run as a user runs it, in a process of its own with every warning shown (`-W default`), for
    tests/test_comparison.py, tests/test_terminal.py and the UI test: root, overrides, exit code,
    printed table (stdout) and messages (stderr), the client, the parent run and the children by
    model."""
    from mlflow.tracking import MlflowClient

    root = tmp_path_factory.mktemp("comparison")
    overrides = [f"tracking.tracking_uri=sqlite:///{root}/mlflow.db", f"data.data_dir={root / 'data'}"]
    done = subprocess.run(
        [sys.executable, "-W", "default", "-m", "mcgru", "compare", "bouc_wen", "--preset", "smoke",
         "--models", "gru", "lstm", "mcgru", *[a for o in overrides for a in ("--set", o)]],
        capture_output=True, text=True, timeout=600,
        env={**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})  # one torch thread
    client = MlflowClient(f"sqlite:///{root}/mlflow.db")
    experiment = client.get_experiment_by_name("mcgru")
    runs = client.search_runs([experiment.experiment_id]) if experiment else []
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = {r.data.tags["model"]: r for r in runs if "mlflow.parentRunId" in r.data.tags}
    return types.SimpleNamespace(root=root, overrides=overrides, code=done.returncode, printed=done.stdout,
                                 err=done.stderr, client=client, experiment=experiment, parents=parents,
                                 children=children)
