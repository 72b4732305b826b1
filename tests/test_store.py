"""Results found from anywhere (`mcgru.platform.home`): the home is $MCGRU_HOME, else the project root,
else the working directory; a smoke training run from a subfolder of a project lands in the
project's store and data folder, and predict / evaluate by RUN_ID find it from another
subfolder, copying nothing to /tmp; a RUN_ID that is not in the store is answered in one line
naming the store searched, and creates nothing; tuned configs are named by case, model and
preset, in the home. (Downloads from a tracking server: tests/test_cluster_tracking.py.)"""

from __future__ import annotations

import contextlib
import io
import tempfile
from pathlib import Path

import pytest
from mlflow import MlflowClient

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import TrackingConfig, load_config
from mcgru.data.cache import resolve_data_dir
from mcgru.platform import home
from mcgru.platform.files import create_private

pytestmark = pytest.mark.usefixtures("one_thread")

UNKNOWN = "0123456789abcdef0123456789abcdef"
PREDICT = ["--record", "farfield/12a", "--pga", "0.5", "--mass", "150", "--stiffness", "40000"]


@pytest.fixture(autouse=True)
def no_settings(monkeypatch):
    """Neither $MCGRU_HOME nor $MLFLOW_TRACKING_URI nor $MCGRU_DATA_DIR of the caller's shell."""
    for name in (home.HOME_ENV, home.TRACKING_URI_ENV, "MCGRU_DATA_DIR"):
        monkeypatch.delenv(name, raising=False)


def files(folder: Path) -> dict[str, int]:
    """{relative path: size} of every file under `folder`."""
    return {str(p.relative_to(folder)): p.stat().st_size for p in folder.rglob("*") if p.is_file()}


def our_temporary_folders() -> set[str]:
    return {p.name for p in Path(tempfile.gettempdir()).glob("mcgru-*")}


def test_the_home_is_mcgru_home_else_the_project_root_else_the_working_directory(tmp_path, monkeypatch):
    project = tmp_path / "project"
    deep = project / "notebooks" / "week1"
    deep.mkdir(parents=True)
    (project / "pyproject.toml").write_text("[project]\nname = 'my-study'\n")
    monkeypatch.chdir(deep)
    assert home.root() == project
    assert TrackingConfig().tracking_uri == f"sqlite:///{project}/mlruns/mlflow.db"
    assert resolve_data_dir() == project / "data" and resolve_data_dir("mine") == Path("mine")
    assert home.tuned_path("column", "mcgru", "quick") == project / "tuned" / "column-mcgru-quick.yaml"
    assert tracking.Store.from_config(TrackingConfig()).checkpoint_dir == project / "mlruns" / "checkpoints"
    (project / "notebooks" / "mlruns").mkdir()  # a store folder is a root too, the nearest wins
    assert home.root() == project / "notebooks"
    (project / "notebooks" / "mlruns").rmdir()

    outside = tmp_path / "elsewhere"  # no marker up to /: the working directory
    outside.mkdir()
    monkeypatch.chdir(outside)
    assert home.root() == outside

    monkeypatch.setenv(home.HOME_ENV, str(project / "results"))
    monkeypatch.chdir(deep)
    assert home.root() == project / "results"
    assert home.optuna_storage_uri() == f"sqlite:///{project}/results/mlruns/optuna.db"
    monkeypatch.setenv(home.TRACKING_URI_ENV, "http://mlflow-host:5000")  # MLflow's own setting wins
    assert TrackingConfig().tracking_uri == "http://mlflow-host:5000"
    assert TrackingConfig(tracking_uri="sqlite:///x.db").tracking_uri == "sqlite:///x.db"
    store = tracking.Store.from_config(TrackingConfig())
    assert store.checkpoint_dir == project / "results" / "mlruns" / "checkpoints"
    assert not (project / "results").exists()  # a store of a config creates nothing


@pytest.mark.parametrize("command", [["predict", UNKNOWN, *PREDICT, "--out", "out.csv"], ["evaluate", UNKNOWN],
                                     ["compare", "--runs", UNKNOWN, UNKNOWN[::-1]]])
def test_an_unknown_run_id_names_the_store_searched_and_creates_nothing(command, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    before = our_temporary_folders()
    assert main(command) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert f"no run '{UNKNOWN}' in sqlite:///{tmp_path}/mlruns/mlflow.db: no MLflow store is there" in err
    assert command[0] == "compare" or f"{UNKNOWN}: no such checkpoint file, and no run" in err
    assert list(tmp_path.iterdir()) == [] and our_temporary_folders() == before


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A user's project folder (a pyproject.toml) and a smoke training started in a subfolder of
    it: returns the project and the run id."""
    project = tmp_path_factory.mktemp("project")
    (project / "pyproject.toml").write_text("[project]\nname = 'my-study'\n")
    (project / "notebooks").mkdir()
    with pytest.MonkeyPatch.context() as patch:
        for name in (home.HOME_ENV, home.TRACKING_URI_ENV, "MCGRU_DATA_DIR"):
            patch.delenv(name, raising=False)
        patch.chdir(project / "notebooks")
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["train", "linear", "--preset", "smoke", "--devices", "1"]) == 0
        metrics = dict(line.split(maxsplit=1) for line in out.getvalue().splitlines() if line.startswith("run_id"))
    return project, metrics["run_id"].strip()


def test_a_training_in_a_subfolder_lands_in_the_project(project):
    project, run_id = project
    assert list((project / "notebooks").iterdir()) == []
    assert (project / "mlruns" / "mlflow.db").is_file() and list((project / "data").glob("linear-smoke-*.h5"))
    run = MlflowClient(f"sqlite:///{project}/mlruns/mlflow.db").get_run(run_id)
    assert run.info.artifact_uri.startswith((project / "mlruns" / "artifacts").as_uri())
    assert list((project / "mlruns" / "checkpoints" / run_id).glob("best-*.ckpt"))


def test_predict_and_evaluate_find_the_run_from_another_subfolder_copying_nothing(project, monkeypatch, capsys):
    project, run_id = project
    elsewhere = project / "records"
    elsewhere.mkdir(exist_ok=True)
    monkeypatch.chdir(elsewhere)
    before = our_temporary_folders()
    assert main(["predict", run_id, *PREDICT, "--out", "out.csv"]) == 0
    assert main(["evaluate", run_id]) == 0
    assert "farfield/r2" in capsys.readouterr().out
    assert [p.name for p in elsewhere.iterdir()] == ["out.csv"]
    assert our_temporary_folders() == before  # the checkpoint was read in the store, not copied
    client = MlflowClient(f"sqlite:///{project}/mlruns/mlflow.db")
    assert "farfield/r2" in client.get_run(run_id).data.metrics

    stored = files(project / "mlruns")
    assert main(["evaluate", UNKNOWN]) == 2  # a store that exists but lacks the run: changed in nothing
    assert capsys.readouterr().err == (f"mcgru evaluate: error: {UNKNOWN}: no such checkpoint file, and no run "
                                       f"'{UNKNOWN}' in sqlite:///{project}/mlruns/mlflow.db\n")
    assert files(project / "mlruns") == stored

    other = project / "other-home"
    monkeypatch.setenv(home.HOME_ENV, str(other))  # another home: not this project's store
    assert main(["predict", run_id, *PREDICT, "--out", "again.csv"]) == 2
    assert f"in sqlite:///{other}/mlruns/mlflow.db: no MLflow store is there" in capsys.readouterr().err
    assert not other.exists() and not (elsewhere / "again.csv").exists()


def test_the_ui_hint_names_the_store_used_and_the_command_that_serves_it(project):
    project, run_id = project
    store = tracking.Store.from_config(TrackingConfig(tracking_uri=f"sqlite:///{project}/mlruns/mlflow.db"))
    experiment_id = store.find_run(run_id).info.experiment_id
    hint = tracking.ui_hint(store, experiment_id, run_id)
    assert hint.startswith(f"MLflow store sqlite:///{project}/mlruns/mlflow.db; in the UI: "
                           f"http://127.0.0.1:5000/#/experiments/{experiment_id}/runs/{run_id}")
    assert hint.endswith(f"(serve it: mlflow ui --backend-store-uri sqlite:///{project}/mlruns/mlflow.db "
                         f"--default-artifact-root {(project / 'mlruns' / 'artifacts').as_uri()} "
                         "--host 127.0.0.1 --port 5000)")
    server = tracking.Store.from_config(TrackingConfig(tracking_uri="http://mlflow-host:5000"))
    assert tracking.ui_command(server) is None
    assert tracking.ui_hint(server, "1") == ("MLflow store http://mlflow-host:5000; in the UI: "
                                             f"{tracking.ui_url('http://mlflow-host:5000', '1')}")


def test_tuned_reads_the_file_of_its_preset_and_names_the_one_missing(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(home.HOME_ENV, str(tmp_path))
    smoke = home.tuned_path("linear", "mcgru", "smoke")
    assert smoke == tmp_path / "tuned" / "linear-mcgru-smoke.yaml"
    smoke.parent.mkdir()
    smoke.write_text("model:\n  hidden_size: 7\n")
    assert load_config("linear", "mcgru", "smoke", tuned=True).model.hidden_size == 7
    quick = load_config("linear", "mcgru", "quick", tuned="smoke")  # the smoke study's at the quick preset
    assert quick.model.hidden_size == 7 and quick.data.preset == "quick"
    assert load_config("linear", "mcgru", "quick").model.hidden_size != 7
    with pytest.raises(ValueError) as error:
        load_config("linear", "mcgru", "quick", tuned=True)
    assert str(error.value) == (
        f"no tuned config {tmp_path}/tuned/linear-mcgru-quick.yaml: `make tune CASE=linear MODEL=mcgru "
        "PRESET=quick` writes it; tuned on smoke instead: --tuned smoke (make train ... TUNED=smoke); "
        "or leave out --tuned")

    assert main(["train", "linear", "--preset", "quick", "--tuned", "--print-config"]) == 2
    assert capsys.readouterr().err == f"mcgru train: error: {error.value}\n"
    assert main(["train", "linear", "--preset", "quick", "--tuned", "smoke", "--print-config"]) == 0
    assert "hidden_size: 7\n" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["train", "linear", "--tuned", "smok"])
    assert "argument --tuned: invalid choice: 'smok'" in capsys.readouterr().err


def test_the_stores_mcgru_creates_are_their_owners_only(tmp_path):
    """A new MLflow SQLite store and a new Optuna SQLite storage: mode 0600 (runs' params, studies'
    trials), whatever the umask; a file that exists already is left as it is."""
    import stat

    from mcgru import tuning

    tracking.create_store(f"sqlite:///{tmp_path}/mlruns/mlflow.db")
    tuning.open_storage(f"sqlite:///{tmp_path}/mlruns/optuna.db")
    for name in ("mlflow.db", "optuna.db"):
        assert stat.S_IMODE((tmp_path / "mlruns" / name).stat().st_mode) == 0o600, name
    shared = tmp_path / "shared.db"
    shared.touch(mode=0o644)
    shared.chmod(0o644)
    create_private(shared)
    assert stat.S_IMODE(shared.stat().st_mode) == 0o644
