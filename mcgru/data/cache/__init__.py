"""Cached datasets: one HDF5 file per dataset, keyed by a hash of everything that generated it.

A dataset is ``<data_dir>/<case>-<preset>[-<variant>]-<hash12>.h5`` (data_dir: argument, else the
environment variable ``MCGRU_DATA_DIR``, else ``data/``) with sidecars ``.inputs`` (the cheap key
that finds it again in well under a second), ``.summary.json`` (`summarize`) and, while a build
is under way, ``.parts/`` (resumable results) and ``.lock``. The concerns, one module each:

* `mcgru.data.cache.paths`: where datasets live and how their files are named;
* `mcgru.data.cache.hashing`: the dataset hash (what generates the data, the simulator's code
  included) and the cheap request key;
* `mcgru.data.cache.layout`: the HDF5 layout, its content checksum and `verify`;
* `mcgru.data.cache.build`: `find_or_build` under a lock, the resumable simulation;
* `mcgru.data.cache.summary`: per-structure counts and ranges, the printed table.

No torch here: `mcgru data` stays quick.
"""

from mcgru.data.cache.build import build_dataset, find_dataset, find_or_build
from mcgru.data.cache.layout import (
                                     CONTENT_DIGEST_ATTR,
                                     FORMAT_VERSION,
                                     KEPT_STATUS,
                                     STATUS,
                                     content_digest,
                                     valid_steps,
                                     verify,
)
from mcgru.data.cache.paths import DATA_DIR_ENV, resolve_data_dir
from mcgru.data.cache.summary import OUTCOMES, format_summary, load_summary, outcomes, summarize

__all__ = ["build_dataset", "find_dataset", "find_or_build", "verify", "content_digest", "valid_steps",
           "CONTENT_DIGEST_ATTR", "FORMAT_VERSION", "KEPT_STATUS", "STATUS", "DATA_DIR_ENV", "resolve_data_dir",
           "OUTCOMES", "format_summary", "load_summary", "outcomes", "summarize"]
