"""Secrets out of what mcgru logs, prints and saves: `masked` (text), `masked_values` (a config).

A tracking URI or a storage URL may carry credentials that MLflow, SQLAlchemy and Optuna accept:
``http://user:pw@mlflow-host:5000``, ``postgresql://user:pw@db-host/mlflow``,
``...?password=pw``. Everything that leaves a command goes through here first: a run's params,
tags and `config.yaml`, the config in its checkpoint, ``--print-config``, printed lines and
error messages. The commands themselves keep using the real values; a masked value read back
(a run's `config.yaml`) is never used to connect (`mcgru.tracking.run_config`).

The values of the environment's secret variables (`SECRET_ENV`: MLflow's client and server
credentials) are masked wherever they appear, too.
"""

from __future__ import annotations

import os
import re
from typing import Any

MASK = "***"
SECRET_ENV = ("MLFLOW_TRACKING_PASSWORD", "MLFLOW_TRACKING_TOKEN", "MLFLOW_AUTH_ADMIN_PASSWORD",
              "MLFLOW_FLASK_SERVER_SECRET_KEY", "PGPASSWORD")
"""Environment variables whose values are secrets: masked wherever they appear."""
SECRET_ENV_MIN_LENGTH = 6
"""Shorter values of `SECRET_ENV` are not searched for (they would mask common words)."""

# scheme://user:password@ (the password up to the authority's last "@", so an unescaped "@" in
# it is masked too); a user name alone is kept
_PASSWORD = re.compile(r"(?P<head>\b[A-Za-z][A-Za-z0-9+.-]*://[^:/?#@\s]*:)[^/?#\s]*(?=@)")
# ?password=... &access_token=... &X-Amz-Signature=... &sig=... in a URL's query: a parameter
# whose name ends with one of these words, or is sig, key or api_key
_QUERY_SECRET = re.compile(
    r"(?P<head>[?&;](?:[^=&#\s]*(?:password|passwd|pwd|token|secret|signature)|sig|key|api_?key)=)[^&#\s]*",
    re.IGNORECASE)


def masked(text: str) -> str:
    """``text`` with every credential in it replaced by `MASK`: URL passwords
    (``http://user:***@host``), secret query parameters (``?password=***``) and the values of
    `SECRET_ENV`; anything else as it was."""
    text = _QUERY_SECRET.sub(rf"\g<head>{MASK}", _PASSWORD.sub(rf"\g<head>{MASK}", text))
    for name in SECRET_ENV:
        value = os.environ.get(name, "")
        if len(value) >= SECRET_ENV_MIN_LENGTH:
            text = text.replace(value, MASK)
    return text


def masked_values(content: Any) -> Any:
    """``content`` (plain containers: a config's `to_dict`) with every string `masked`, recursively."""
    if isinstance(content, str):
        return masked(content)
    if isinstance(content, dict):
        return {key: masked_values(value) for key, value in content.items()}
    if isinstance(content, (list, tuple)):
        return type(content)(masked_values(value) for value in content)
    return content
