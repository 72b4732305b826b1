"""No secret leaves a command: `mcgru.platform.masking` against SQLAlchemy's own password masking, and the
places a config is shown (``--print-config``, params, `config.yaml`, a checkpoint's config, the
UI's address, error messages) without starting any server. tests/test_server_auth.py searches a
real run on an authenticating tracking server."""

from __future__ import annotations

import os
import re
from unittest import mock

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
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
    code = main(["tune", "linear", "--model", "mcgru", "--preset", "smoke", "--rungs", "1", "--devices", "1",
                 "--storage", f"mysql://root:{SECRET}@db-host/optuna", "--set", f"tracking.tracking_uri={SERVER}",
                 "--set", "model.hidden_size=32", "--set", "data.batch_size=32"])  # a default inside the space
    error = capsys.readouterr().err
    assert code == 2 and "mysql is not supported" in error, error
    assert SECRET not in error and "root:***@db-host" in error


# -- every form a credential takes (issue 33) ------------------------------------------------------

@pytest.mark.parametrize("text, shown", [
    # passwords SQLAlchemy takes unescaped: it reads the password up to the first "@" after the
    # user's ":" ("/", ":", "?", "#" included); the mask runs to the last "@", over what the user meant
    (f"postgresql://u:pa/ss{SECRET}@db/optuna", "postgresql://u:***@db/optuna"),
    (f"postgresql+psycopg2://u:p@ss/word{SECRET}@db:5432/optuna", "postgresql+psycopg2://u:***@db:5432/optuna"),
    (f"mysql://u:a:b?c#d{SECRET}@db/x?charset=utf8", "mysql://u:***@db/x?charset=utf8"),
    (f"postgresql://u@corp:{SECRET}@db/x", "postgresql://u@corp:***@db/x"),  # SQLAlchemy's user "u@corp"
    (f"--storage=postgresql://u:two words{SECRET}@db/x", "--storage=postgresql://u:***@db/x"),  # one argument
    # libpq's key=value connection strings, quoted or not
    (f"host=db port=5432 password={SECRET} dbname=optuna", "host=db port=5432 password=*** dbname=optuna"),
    (f"host=db password = 'with \\' {SECRET}' user=u", "host=db password = *** user=u"),
    (f"connect('dbname=x sslpassword={SECRET}') failed", "connect('dbname=x sslpassword=*** failed"),  # to a space
    # Azure storage connection strings: the account key, a SAS
    (f"DefaultEndpointsProtocol=https;AccountName=acct;AccountKey={SECRET}+/Ab==;EndpointSuffix=core.windows.net",
     "DefaultEndpointsProtocol=https;AccountName=acct;AccountKey=***;EndpointSuffix=core.windows.net"),
    (f"BlobEndpoint=https://acct.blob.core.windows.net/;SharedAccessSignature=sv=2022-11-02&ss=b&sig={SECRET}",
     "BlobEndpoint=https://acct.blob.core.windows.net/;SharedAccessSignature=***"),
    # HTTP authorization headers, as a header line or a printed dict
    (f"Authorization: Bearer {SECRET}.eyJzdWIi.x-y_z", "Authorization: Bearer ***"),
    (f"-H 'authorization: Basic {SECRET}YWxpY2U6=' http://host", "-H 'authorization: Basic ***' http://host"),
    (f"headers={{'Authorization': 'Bearer {SECRET}', 'Accept': '*/*'}}",
     "headers={'Authorization': 'Bearer ***', 'Accept': '*/*'}"),
    (f"AWS_SECRET_ACCESS_KEY={SECRET} AWS_ACCESS_KEY_ID=AKIAEXAMPLE",
     "AWS_SECRET_ACCESS_KEY=*** AWS_ACCESS_KEY_ID=AKIAEXAMPLE"),
    (f'{{"password": "{SECRET}", "user": "u"}}', '{"password": "***", "user": "u"}'),
])
def test_every_form_of_a_credential_is_masked(text, shown):
    assert masking.masked(text) == shown


@pytest.mark.parametrize("text", [
    "http://mlflow-host:5000 is down; mail admin@example.org",  # a port, then an address
    "https://registry.example.org:443/pkg@1.0.2 and https://host/users/@me",  # "@" in a path
    "mcgru tune --storage postgresql://mcgru@db:5432/optuna --set tracking.tracking_uri=http://host:5000",
    "sqlite:////tmp/a:b@c/mlflow.db",
    "--password-file /run/secrets/admin SERVER_PASSWORD_FILE=/run/secrets/admin --set trainer.max_epochs=2",
    "the admin password of $MLFLOW_AUTH_ADMIN_PASSWORD has 5 characters; key: value, token count 3",
    "wasbs://container@acct.blob.core.windows.net/artifacts AccountName=acct;EndpointSuffix=core.windows.net",
    "Authorization required (401); set MLFLOW_TRACKING_USERNAME",
])
def test_text_without_credentials_is_kept(text):
    assert masking.masked(text) == text


@pytest.mark.parametrize("url, typed", [
    ("postgresql://u:PA/SS@db/x", "PA/SS"), ("postgresql://u:P@SS@db/x", "P@SS"),
    ("postgresql://u:P@SS/WORD@db/x", "P@SS/WORD"), ("postgresql://u:P?W#X@db/x?sslmode=require", "P?W#X"),
    ("mysql+pymysql://u:P%40W%ZZ@db:3306/x", "P%40W%ZZ"), ("postgresql://u:P W@db/x", "P W"),
    ("postgresql://u@x:PW@db/x", "PW"), ("postgresql://db:5432/x?sslcert=/a@b", "5432/x"),
])
def test_the_password_sqlalchemy_connects_with_is_masked(url, typed):
    """What SQLAlchemy reads as the password (what it hands the driver: with an unescaped "@", less
    than was typed) is gone, and so is what was typed."""
    password = make_url(url).password
    shown = masking.masked(url)
    assert password and password not in shown and typed not in shown, shown
    assert make_url(shown).password == masking.MASK


@pytest.mark.parametrize("name", [
    "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "AZURE_STORAGE_ACCESS_KEY", "AZURE_STORAGE_KEY",
    "AZURE_STORAGE_CONNECTION_STRING", "AZURE_STORAGE_SAS_TOKEN", "AZURE_CLIENT_SECRET", "DATABRICKS_TOKEN",
    "PGPASSWORD", "MLFLOW_TRACKING_TOKEN",
])
def test_the_values_of_every_secret_variable_are_masked(monkeypatch, name):
    monkeypatch.setenv(name, f"v@lue {SECRET}")
    assert masking.masked(f"it said v@lue {SECRET} twice: v@lue {SECRET}.") == "it said *** twice: ***."


def test_a_command_line_is_masked_argument_by_argument():
    argv = ["mcgru", "tune", "--storage", f"postgresql://u:two words{SECRET}@db/x",
            f"--set=tracking.tracking_uri=http://a:{SECRET}@h:5000", "--study", "my study"]
    shown = masking.masked_command(argv)
    assert SECRET not in shown
    assert shown == ("mcgru tune --storage 'postgresql://u:***@db/x' "
                     "'--set=tracking.tracking_uri=http://a:***@h:5000' --study 'my study'")


# -- property-based: every password, every form; text without one is kept ---------------------------

_FAST = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
_CHARACTER = st.characters(exclude_categories=("Cs",))  # any character that is text
_SECRET = st.text(_CHARACTER, min_size=1, max_size=16)
_DATABASES = ("postgresql", "postgresql+psycopg2", "mysql+pymysql", "sqlite+pysqlcipher")


def _database_url(scheme: str, password: str) -> tuple[str, str]:
    """A URL of `scheme` whose password is `password` as typed, and the same URL masked."""
    user, tail = ("", "/tmp/study.db") if scheme.startswith("sqlite") else ("mcgru", "db-host:5432/optuna")
    return f"{scheme}://{user}:{password}@{tail}", f"{scheme}://{user}:{masking.MASK}@{tail}"


@_FAST
@given(scheme=st.sampled_from(_DATABASES), password=_SECRET, form=st.sampled_from(["{}", "--storage={}", "uri={}"]))
def test_any_database_password_is_masked_in_a_value_or_an_argument(scheme, password, form):
    """Every character SQLAlchemy takes in a password as typed (it reads up to the first "@", so
    with an "@" in it, it connects with less; the mask takes all): in a whole value or argument,
    spaces and newlines included."""
    url, shown = _database_url(scheme, password)
    assert masking.masked(form.format(url)) == form.format(shown)
    assert make_url(shown).password == masking.MASK
    assert masking.masked(shown) == shown  # masking twice changes nothing


@_FAST
@given(scheme=st.sampled_from(_DATABASES),
       password=st.text(st.characters(exclude_categories=("Cs", "Zs", "Zl", "Zp", "Cc")), min_size=1, max_size=16))
def test_any_database_password_without_spaces_is_masked_in_running_text(scheme, password):
    url, shown = _database_url(scheme, password)
    assert masking.masked(f"cannot open {url} (timeout); mail admin@example.org") == \
        f"cannot open {shown} (timeout); mail admin@example.org"


@_FAST
@given(password=st.text(st.characters(exclude_categories=("Cs",), exclude_characters="/?#"), min_size=1, max_size=16)
       .filter(lambda p: not re.match(r"\d*(\s|$)", p)))  # digits then a space: a port, as urllib reads it
def test_any_http_password_is_masked(password):
    """An http URL's password may hold anything but what ends its authority ("/", "?", "#": RFC 3986
    and urllib, which takes the last "@")."""
    url = f"https://alice:{password}@mlflow-host:5000/api/2.0"
    assert masking.masked(url) == "https://alice:***@mlflow-host:5000/api/2.0"


@_FAST
@given(password=st.text(_CHARACTER, min_size=1, max_size=16))
def test_any_libpq_password_is_masked(password):
    """libpq's key=value string, its value quoted (escapes: \\' and \\\\), or bare when it has no
    space, quote or backslash."""
    bare = not re.search(r"[\s'\"\\]", password)
    value = password if bare else "'" + password.replace("\\", "\\\\").replace("'", "\\'") + "'"
    assert masking.masked(f"host=db password={value} dbname=optuna") == "host=db password=*** dbname=optuna"


@_FAST
@given(key=st.text(st.characters(exclude_categories=("Cs", "Zs", "Zl", "Zp", "Cc"), exclude_characters=";"),
                   min_size=1, max_size=40))
def test_any_azure_account_key_is_masked(key):
    text = f"DefaultEndpointsProtocol=https;AccountName=acct;AccountKey={key};EndpointSuffix=core.windows.net"
    assert masking.masked(text) == \
        "DefaultEndpointsProtocol=https;AccountName=acct;AccountKey=***;EndpointSuffix=core.windows.net"


@_FAST
@given(scheme=st.sampled_from(["Bearer", "Basic", "bearer", "Token"]),
       token=st.from_regex(r"[A-Za-z0-9\-._~+/]+=*", fullmatch=True), quote=st.sampled_from(["", "'", '"']))
def test_any_authorization_header_is_masked(scheme, token, quote):
    assert masking.masked(f"-H {quote}Authorization: {scheme} {token}{quote} {SERVER}") == \
        f"-H {quote}Authorization: {scheme} ***{quote} http://alice:***@mlflow-host:5000"


@_FAST
@given(name=st.sampled_from(masking.SECRET_ENV),
       value=st.text(st.characters(exclude_categories=("Cs",), exclude_characters="<>\x00"), min_size=6, max_size=24)
       .filter(str.strip))
def test_any_value_of_a_secret_variable_is_masked(name, value):
    with mock.patch.dict(os.environ, {name: value}):
        assert masking.masked(f"<<{value}>> and <<{value}>>") == "<<***>> and <<***>>"


_WORD = st.from_regex(r"[A-Za-z0-9_.,;()'\"-]{1,12}", fullmatch=True)
_HOST = st.from_regex(r"[a-z][a-z0-9-]{0,10}(\.[a-z]{2,5}){0,2}", fullmatch=True)
_PLAIN = st.one_of(
    _WORD,
    st.builds("{}://{}@{}:{}/{}".format, st.sampled_from(_DATABASES[:3]), _WORD.filter(lambda w: ":" not in w),
              _HOST, st.integers(1, 65535), _WORD),
    st.builds("{}://{}:{}/{}".format, st.sampled_from(["http", "https", "mlflow-artifacts", "s3"]), _HOST,
              st.integers(1, 65535), st.from_regex(r"[\w@./-]{0,20}", fullmatch=True)),
    st.builds("sqlite:////{}".format, st.from_regex(r"[\w@:./-]{0,20}", fullmatch=True)),
    st.builds("{}@{}".format, _WORD, _HOST),
    st.builds("{}={}".format, st.sampled_from(["host", "port", "dbname", "user", "sslmode", "AccountName",
                                               "EndpointSuffix", "trainer.max_epochs", "--password-file"]), _WORD),
)


@_FAST
@given(first=_WORD, rest=st.lists(_PLAIN, max_size=8))
def test_text_without_credentials_is_unchanged(first, rest):
    """Words, URLs without a password (ports, users, "@" in a path), addresses and settings."""
    text = " ".join([first, *rest])
    assert masking.masked(text) == text
    for value in rest:  # and each alone, as a config value
        assert masking.masked(value) == value
