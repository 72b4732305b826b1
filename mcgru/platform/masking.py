"""Secrets out of what mcgru logs, prints and saves: `masked` (text), `masked_command` (a command
line), `masked_values` (a config).

A tracking URI, a storage URL or a connection string may carry credentials that MLflow,
SQLAlchemy, Optuna, libpq and the artifact stores accept. Everything that leaves a command goes
through `masked` first: a run's params, tags and `config.yaml`, the config in its checkpoint,
``--print-config``, printed lines, log lines, error messages and the owner records of locks. The
commands themselves keep using the real values; a masked value read back (a run's `config.yaml`)
is never used to connect (`mcgru.tracking.run_config`).

One rule masks every form, each replaced by `MASK`:

- a URL's password, ``scheme://user:***@host``: from the ``:`` after the user to the URL's last
  ``@``. SQLAlchemy reads a database URL's password up to the first ``@`` after that ``:``
  ("/", ":", "?", "#" and spaces included) and the host after it, so it connects with less than
  the user typed when the password holds an unescaped ``@``; the mask covers both readings. An
  http(s) URL (or any scheme that is not a SQLAlchemy dialect) ends its authority at "/", "?" or
  "#" (RFC 3986, urllib): ``http://host:5000/a@b`` is a port and a path, not a password. A URL
  ends at the first whitespace, unless it begins the text (a value, an argument, ``--opt=URL``)
  and nothing after its last ``@`` is whitespace: then its password may hold spaces;
- ``key=value`` pairs whose key names a secret (`SECRET_KEYS`: ``password``, ``sslpassword``,
  ``AccountKey``, ``SharedAccessSignature``, ``AWS_SECRET_ACCESS_KEY``, ``api_key``...): in a
  URL's query (``?password=...&sig=...``), in ``;``-separated connection strings (Azure's
  ``AccountKey=...;``), as words (libpq's ``host=db password='...'``, quoted or not), and quoted
  (``"password": "..."``: JSON, a printed dict);
- the credentials of an ``Authorization:`` header (``Bearer``, ``Basic``, ...);
- the values of the environment's secret variables (`SECRET_ENV`), wherever they appear.
"""

from __future__ import annotations

import functools
import os
import re
import shlex
from collections.abc import Iterable
from typing import Any

MASK = "***"
SECRET_ENV = (
    "MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_TOKEN", "MLFLOW_AUTH_ADMIN_PASSWORD",  # MLflow's client, server
    "MLFLOW_FLASK_SERVER_SECRET_KEY", "PGPASSWORD",  # and libpq's
    "AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN",  # S3 artifact stores
    "AZURE_STORAGE_ACCESS_KEY", "AZURE_STORAGE_KEY", "AZURE_STORAGE_CONNECTION_STRING",  # Azure Blob Storage
    "AZURE_STORAGE_SAS_TOKEN", "AZURE_CLIENT_SECRET",
    "DATABRICKS_TOKEN")
"""Environment variables whose values are secrets: masked wherever they appear (not AZURE_STORAGE_ACCOUNT:
an account's name is in every URL of it)."""
SECRET_ENV_MIN_LENGTH = 6
"""Shorter values of `SECRET_ENV` are not searched for (they would mask common words)."""
SECRET_KEYS = (r"[\w.-]*(?:password|passwd|pwd|token|secret|signature|secret_?key|access_?key|account_?key"
               r"|api_?key)")
"""The names of ``key=value`` pairs whose value is a secret (a regular expression, any case): those
ending in one of these words; in a query and a ``;``-separated string also ``sig`` and ``key``."""

# scheme://user: -- the user as SQLAlchemy reads it (anything up to ":" or "/", "@" included), no space
_URL_HEAD = re.compile(r"(?<![\w+.-])(?P<scheme>[A-Za-z][A-Za-z0-9+.-]*)://(?P<user>[^\s:/]*):")
# what may come before a URL that begins a value: "--storage=", "tracking.tracking_uri="
_VALUE_PREFIX = re.compile(r"(?:-{0,2}[\w.-]+=)*")
# digits after "host:" that end the authority or the URL: a port (in a URL that is not a database's)
_PORT = re.compile(r"\d*(?=[/?#\s]|\Z)")
_WHITESPACE = re.compile(r"\s")
_QUOTED_VALUE = r"'(?:\\.|[^'\\])*'|\"(?:\\.|[^\"\\])*\""
_RULES = tuple(re.compile(rule, re.IGNORECASE | re.DOTALL) for rule in (
    # a URL's query: ?password=...&access_token=...&X-Amz-Signature=...&sig=...
    rf"(?P<head>(?<=[?&])(?:{SECRET_KEYS}|sig|key)=)[^&#\s]*",
    # ;-separated connection strings: Azure's AccountKey=...;SharedAccessSignature=...; ODBC's PWD={...};
    rf"(?P<head>(?<=;)(?:{SECRET_KEYS}|sig|key)=)(?:\{{[^}}]*\}}|[^;\s]*)",
    # key=value words: libpq's conninfo (password = '...', quoted or not), the environment's NAME=value
    rf"(?P<head>(?:^|(?<=[\s,(\[{{\"']))(?:{SECRET_KEYS})\s*=\s*)(?:{_QUOTED_VALUE}|(?:\\.|[^\s\\])+)",
    # a quoted key and value: JSON, a printed dict
    rf"(?P<head>(?P<q>['\"])(?:{SECRET_KEYS})(?P=q)\s*:\s*(?P<v>['\"]))(?:\\.|(?!(?P=v))[^\\])*(?P<tail>(?P=v))",
    # an HTTP Authorization header's credentials, its scheme kept
    r"(?P<head>\bauthorization['\"]?\s*[:=]\s*['\"]?(?:(?:bearer|basic|token|negotiate|digest)\s+)?)[^\s'\",]+",
))


def masked(text: str) -> str:
    """``text`` with every credential in it replaced by `MASK` (the forms: the module docstring):
    the values of `SECRET_ENV`, URL passwords (``http://user:***@host``), secret ``key=value`` pairs
    (``?password=***``, ``AccountKey=***;``, ``password='***'``) and ``Authorization: Bearer ***``;
    anything else as it was. Masking a masked text changes nothing."""
    for name in SECRET_ENV:
        value = os.environ.get(name, "")
        if len(value) >= SECRET_ENV_MIN_LENGTH:
            text = text.replace(value, MASK)
    text = _masked_urls(text)
    for rule in _RULES:
        text = rule.sub(lambda match: match["head"] + MASK + (match.groupdict().get("tail") or ""), text)
    return text


def masked_command(argv: Iterable[str]) -> str:
    """A command line, one shell word per argument (`shlex.join`), each argument `masked` as a whole
    value: a URL argument's password may hold spaces (``--storage 'postgresql://u:***@db/x'``)."""
    return shlex.join(masked(str(argument)) for argument in argv)


def masked_values(content: Any) -> Any:
    """``content`` (plain containers: a config's `to_dict`) with every string `masked`, recursively."""
    if isinstance(content, str):
        return masked(content)
    if isinstance(content, dict):
        return {key: masked_values(value) for key, value in content.items()}
    if isinstance(content, (list, tuple)):
        return type(content)(masked_values(value) for value in content)
    return content


def _masked_urls(text: str) -> str:
    """``text`` with the password of every URL in it replaced by `MASK` (the rule: the module docstring)."""
    value_start = _VALUE_PREFIX.match(text).end()
    pieces, position = [], 0
    while (head := _URL_HEAD.search(text, position)) is not None:
        end = _password_end(text, head, whole=head.start() == value_start)
        pieces.append(text[position:head.end()] + ("" if end is None else MASK))
        position = head.end() if end is None else end
    return "".join(pieces) + text[position:]


def _password_end(text: str, head: re.Match, whole: bool) -> int | None:
    """Where the password that follows ``head`` (``scheme://user:``) ends: the URL's last "@" (an
    index of ``text``), or None when the URL has no password. ``whole``: the URL begins the text,
    so it may run past whitespace up to a last "@" that no whitespace follows."""
    start = head.end()
    if not _is_database(head["scheme"]) and (re.search(r"[?#]", head["user"]) or _PORT.match(text, start)):
        return None  # "host:5000/...": an authority that ends before any "@"
    stop = _WHITESPACE.search(text, start)
    end = len(text) if stop is None else stop.start()
    last = text.rfind("@")
    if whole and last >= end and not _WHITESPACE.search(text, last):
        end = len(text)
    at = text.rfind("@", start, end)
    return None if at < 0 else at


@functools.lru_cache(maxsize=64)
def _is_database(scheme: str) -> bool:
    """Whether ``scheme`` (``dialect[+driver]``) is a database URL's, which SQLAlchemy reads: its
    password runs over "/", "?" and "#"."""
    return scheme.split("+", 1)[0].lower() in _dialects()


@functools.lru_cache(maxsize=1)
def _dialects() -> frozenset[str]:
    """SQLAlchemy's dialects: its own, mariadb (an alias of its own), those that installed packages
    register, and libpq's ``postgres`` scheme. Imported here, on the first URL with a password's
    shape, so that importing mcgru.platform stays light."""
    import importlib.metadata

    from sqlalchemy import dialects

    plugins = {entry.name.split(".")[0] for entry in importlib.metadata.entry_points(group="sqlalchemy.dialects")}
    return frozenset({*dialects.__all__, "mariadb", "postgres", *plugins})
