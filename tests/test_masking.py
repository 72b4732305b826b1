"""No secret leaves a command: `mcgru.platform.masking` against SQLAlchemy's own password masking, and the
places a config is shown (``--print-config``, params, `config.yaml`, a checkpoint's config, the
UI's address, error messages) without starting any server. tests/test_server_auth.py searches a
real run on an authenticating tracking server."""

from __future__ import annotations

import pytest
import yaml
from sqlalchemy.engine import make_url

from mcgru import tracking
from mcgru.cli import main
from mcgru.config import load_config
from mcgru.data.cases import signature
from mcgru.platform import masking
from mcgru.surrogate.module import SurrogateModule

SECRET = "s3cret-Pa55word"
SERVER = f"http://alice:{SECRET}@mlflow-host:5000"


@pytest.mark.parametrize("url", [
    f"postgresql://user:{SECRET}@db-host/mlflow",
    f"postgresql+psycopg2://mcgru:{SECRET}@127.0.0.1:5432/optuna",
    f"mysql+pymysql://root:{SECRET}@db:3306/mlflow?charset=utf8",
    "postgresql://user@db-host/mlflow",  # a user without a password
    "sqlite:////tmp/mlruns/mlflow.db",
])
def test_a_database_url_is_masked_as_sqlalchemy_masks_it(url):
    assert masking.masked(url) == make_url(url).render_as_string(hide_password=True).replace("***", masking.MASK)


@pytest.mark.parametrize("text, shown", [
    (SERVER, "http://alice:***@mlflow-host:5000"),
    (f"https://alice:p@ss{SECRET}@host/mlflow", "https://alice:***@host/mlflow"),  # an unescaped @
    (f"http://host:5000/api?token={SECRET}&x=1", "http://host:5000/api?token=***&x=1"),
    (f"postgresql://db/mlflow?user=u&password={SECRET}", "postgresql://db/mlflow?user=u&password=***"),
    (f"API request to {SERVER}/api/2.0/mlflow/runs/get failed; then postgresql://u:{SECRET}@db/x",
     "API request to http://alice:***@mlflow-host:5000/api/2.0/mlflow/runs/get failed; then postgresql://u:***@db/x"),
    (f"https://bucket.s3/x?X-Amz-Signature={SECRET}&sig={SECRET}", "https://bucket.s3/x?X-Amz-Signature=***&sig=***"),
    ("http://mlflow-host:5000 and file:///tmp/a:b and mlflow-artifacts:/1/2", None),  # nothing to mask
    ("http://mlflow-host:5000/#/experiments/1?viewsShareKey=mcgru-metrics&monkey=1", None),
])
def test_credentials_in_any_text_are_masked_and_the_rest_kept(text, shown):
    assert masking.masked(text) == (text if shown is None else shown)


def test_the_values_of_secret_environment_variables_are_masked_wherever_they_appear(monkeypatch):
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", SECRET)
    monkeypatch.setenv("MLFLOW_TRACKING_TOKEN", "abc")  # too short to search for: common words stay
    assert masking.masked(f"login as alice with {SECRET} failed: abc") == "login as alice with *** failed: abc"
    assert masking.masked_values({"a": [f"x{SECRET}", 1, {"b": (SECRET,)}], "c": None}) == \
        {"a": ["x***", 1, {"b": ("***",)}], "c": None}


@pytest.fixture
def credentialed_config():
    return load_config("linear", "mcgru", "smoke", [f"tracking.tracking_uri={SERVER}",
                                                    f"tracking.artifact_location=s3://key:{SECRET}@bucket/a"])


def test_what_a_run_logs_and_a_checkpoint_keeps_is_masked_and_the_config_keeps_the_real_uri(credentialed_config):
    config = credentialed_config
    assert config.tracking.tracking_uri == SERVER  # what the training connects with
    params = config.flat()
    assert params["tracking.tracking_uri"] == "http://alice:***@mlflow-host:5000"
    assert params["tracking.artifact_location"] == "s3://key:***@bucket/a"
    assert not [key for key, value in params.items() if SECRET in str(value)]
    assert SECRET not in yaml.safe_dump(config.public_dict())
    module = SurrogateModule.from_config(config, signature(config.case))  # its hyper-parameters: in every checkpoint
    assert module.hparams.config == config.public_dict() and SECRET not in str(dict(module.hparams))
    # nothing else changed: every other param is the config's own value
    real = load_config("linear", "mcgru", "smoke").flat()
    assert {k: v for k, v in params.items() if not k.startswith("tracking.")} == \
        {k: v for k, v in real.items() if not k.startswith("tracking.")}


def test_print_config_masks_the_credentials(capsys):
    assert main(["train", "linear", "--preset", "smoke", "--set", f"tracking.tracking_uri={SERVER}",
                 "--print-config"]) == 0
    shown = capsys.readouterr().out
    assert SECRET not in shown and "tracking_uri: http://alice:***@mlflow-host:5000" in shown


def test_the_ui_address_carries_no_credentials_and_the_hint_masks_them(tmp_path):
    store = tracking.Store(SERVER, None, tmp_path)
    assert tracking.ui_url(SERVER, "3", "abc") == tracking.ui_url("http://mlflow-host:5000", "3", "abc")
    hint = tracking.ui_hint(store, "3", "abc")
    assert SECRET not in hint and "alice:***@mlflow-host" in hint
    database = tracking.Store(f"postgresql://u:{SECRET}@db/mlflow", None, tmp_path)
    assert SECRET not in tracking.ui_hint(database, "3")  # its `mlflow ui --backend-store-uri ...` too


def test_an_error_naming_a_credentialed_storage_is_masked(tmp_path, capsys):
    code = main(["tune", "linear", "--model", "mcgru", "--preset", "smoke", "--trials", "1",
                 "--storage", f"mysql://root:{SECRET}@db-host/optuna", "--set", f"tracking.tracking_uri={SERVER}"])
    error = capsys.readouterr().err
    assert code == 2 and "mysql is not supported" in error, error
    assert SECRET not in error and "root:***@db-host" in error
