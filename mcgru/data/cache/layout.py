"""The HDF5 layout of a dataset, its content checksum and its verification.

File ``<data_dir>/<case>-<preset>[-<variant>]-<hash12>.h5``:

* ``/ground_motions`` [n_gm, T] float64: unit-PGA records (m/s² at 1 g), each stored once;
  ``/record_ids`` [n_gm] str; attribute ``record_metadata`` (JSON list of dicts).
* ``/structures`` [n_s, F] float64: the network's features of each structure (the simulator's
  declared features, e.g. mass kg, stiffness N/m); ``/structure_ids`` [n_s] str;
  ``/inputs/<name>`` [n_s] float64: the simulator's inputs of each structure (e.g. height m,
  axial_ratio).
* ``/pga_g`` [n_pga]: PGAs in g.
* per split ``/<split>/cells`` [n, 3] int32 index triples (structure, record, PGA) into the
  arrays above; ``/<split>/responses`` [n, T, R] float32: the R responses of each triple, in
  their units, computed once (splits share no record, so no triple is in two splits);
  ``/<split>/status`` [n] int8 codes into `STATUS`, ``/<split>/reason`` [n] str (why an analysis
  is not "ok") and ``/<split>/valid_steps`` [n] int32: every response is valid on steps
  ``t < valid_steps`` and NaN after, never zero-filled. "ok" and "collapsed" analyses keep their
  history up to the first step whose |drift| passes the case's ``truncation_drift`` (all T steps
  for SDOF cases and for analyses that stay below it); "failed" and "timeout" ones have no
  trustworthy prefix (valid_steps 0).
* attributes: ``hash`` (sha256 hex), ``inputs`` (the canonical JSON that was hashed),
  ``signature`` (JSON, `mcgru.simulate.Signature.to_dict`: the names, units and scalings of the
  inputs, features and responses, the drift), ``format``, ``case``, ``preset``, ``variant``,
  ``dt``, ``n_steps``, ``complete`` (True), where the case has one ``truncation_drift``, and last
  `CONTENT_DIGEST_ATTR`.

Every numeric dataset carries an HDF5 fletcher32 checksum, and ``content_sha256`` is a sha256
over every group, dataset (numbers and strings) and attribute of the file, walking the HDF5 tree
(`content_digest`). `verify` recomputes it, so a truncated, damaged or edited file (a record id,
a metadata attribute) fails; datasets added to the layout later are covered without changes here.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import h5py
import numpy as np

from mcgru import simulate
from mcgru.data.cases import SPLITS

FORMAT_VERSION = "4"
"""Version of the file layout above and of the order of the samples; enters the hash (bump it when
either changes). 3: the simulator's declared features [n_s, F] and responses [n, T, R], their
names and units (``signature``), the inputs under ``/inputs``. 4: the signature lists its drifts
(several, inter-storey ones too)."""

STATUS = simulate.STATUSES
"""Analysis outcomes, stored as int8 codes (index into this tuple)."""
KEPT_STATUS = ("ok", "collapsed")
"""Outcomes whose history (up to its valid steps) is a sample; the others are left out."""

def sha256_json(obj) -> tuple[str, str]:
    """(sha256 hex, canonical JSON text) of a JSON-able object: the dataset hash's form."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest(), text


CONTENT_DIGEST_ATTR = "content_sha256"
"""Root attribute holding `content_digest` of everything else in the file."""


def _framed(hasher, data: bytes) -> None:
    hasher.update(len(data).to_bytes(8, "little"))
    hasher.update(data)


def _value_bytes(value) -> bytes:
    """Bytes of an attribute value or a string element that differ whenever the value differs."""
    if isinstance(value, str):
        return b"s" + value.encode()
    if isinstance(value, bytes):
        return b"b" + value
    array = np.asarray(value)
    if array.dtype.kind == "O":
        hasher = hashlib.sha256()
        for item in array.ravel():
            _framed(hasher, _value_bytes(item))
        return b"o" + repr(array.shape).encode() + hasher.digest()
    return b"n" + array.dtype.str.encode() + repr(array.shape).encode() + array.tobytes()


def content_digest(f: h5py.File, *, block_bytes: int = 1 << 23) -> str:
    """sha256 hex over every group, dataset and attribute of an open HDF5 file, except the
    attribute `CONTENT_DIGEST_ATTR` itself: names, kinds, dtypes, shapes, values (numbers as
    stored, strings as UTF-8), in name order. Large datasets are read in blocks of rows."""
    hasher = hashlib.sha256()

    def attributes(obj):
        for name in sorted(obj.attrs):
            if obj.name == "/" and name == CONTENT_DIGEST_ATTR:
                continue
            _framed(hasher, name.encode())
            _framed(hasher, _value_bytes(obj.attrs[name]))

    def walk(group):
        attributes(group)
        for name in sorted(group):
            item = group[name]
            if isinstance(item, h5py.Group):
                _framed(hasher, b"G" + item.name.encode())
                walk(item)
                continue
            _framed(hasher, b"D" + item.name.encode() + item.dtype.str.encode() + repr(item.shape).encode())
            attributes(item)
            if item.shape is None:  # an empty (null) dataspace holds no values
                continue
            if not item.shape:
                _framed(hasher, _value_bytes(item[()]))
                continue
            strings = h5py.check_string_dtype(item.dtype) is not None
            row_bytes = max(1, item.dtype.itemsize * int(np.prod(item.shape[1:], dtype=np.int64)))
            rows = max(1, block_bytes // row_bytes)
            for start in range(0, item.shape[0], rows):
                block = item[start:start + rows]
                if strings or block.dtype.kind == "O":
                    for element in block.ravel():
                        _framed(hasher, _value_bytes(element))
                else:
                    hasher.update(np.ascontiguousarray(block).tobytes())

    walk(f)
    return hasher.hexdigest()


def verify(path: Path) -> str | None:
    """None if ``path`` is a complete, undamaged dataset, else the reason it is not.

    Checks the ``complete`` flag, that the stored hash is the hash of the stored inputs and
    matches the file name, the shapes, and that `content_digest` of everything in the file
    (every dataset, string and attribute; fletcher32 checksums on read) is the one stored when
    the file was written.
    """
    try:
        with h5py.File(path, "r") as f:
            if not f.attrs.get("complete", False):
                return "it is not marked complete"
            if f.attrs.get("format") != FORMAT_VERSION:  # before reading it in the current layout
                return f"it has the dataset format {f.attrs.get('format')}, not {FORMAT_VERSION}"
            stored = f.attrs.get(CONTENT_DIGEST_ATTR)
            if stored is None:
                return "it has no content checksum (written by an older mcgru)"
            if content_digest(f) != stored:
                return "its contents differ from those written (a dataset, string or attribute was changed)"
            digest, _ = sha256_json(json.loads(f.attrs["inputs"]))
            if digest != f.attrs["hash"] or not path.stem.endswith(digest[:12]):
                return "its hash does not match its contents or its name"
            signature = simulate.Signature.from_dict(json.loads(f.attrs["signature"]))
            n_gm, n_steps = f["ground_motions"].shape
            n_s, n_pga = f["structures"].shape[0], f["pga_g"].shape[0]
            if (n_steps != int(f.attrs["n_steps"]) or f["structures"].shape[1] != len(signature.features)
                    or set(f["inputs"]) != set(signature.input_names)):
                return "its arrays have the wrong shapes"
            for name in ("ground_motions", "structures", "pga_g"):
                f[name][...]
            for split in SPLITS:
                cells = f[split]["cells"][...]
                n = cells.shape[0]
                if (f[split]["responses"].shape != (n, n_steps, len(signature.responses))
                        or f[split]["status"].shape != (n,) or f[split]["reason"].shape != (n,)
                        or f[split]["valid_steps"].shape != (n,)):
                    return f"its {split} arrays have inconsistent shapes"
                if n and (cells.min() < 0 or cells[:, 0].max() >= n_s or cells[:, 1].max() >= n_gm
                          or cells[:, 2].max() >= n_pga):
                    return f"its {split} index triples point outside the arrays"
                f[split]["responses"][...]
                f[split]["status"][...]
                f[split]["reason"][...]
                f[split]["valid_steps"][...]
    except (OSError, KeyError, ValueError) as err:
        return f"it cannot be read ({err})"
    return None


def valid_steps(responses: np.ndarray) -> np.ndarray:
    """[n] int32: the number of leading steps of each row of responses [n, T, R] at which every
    response is finite."""
    finite = np.isfinite(responses).all(axis=2)
    return np.where(finite.all(axis=1), responses.shape[1], np.argmin(finite, axis=1)).astype(np.int32)


def write(f, spec, records, metadata, structures, inputs, cells, responses, status, reason):
    checked = {"fletcher32": True}
    text = h5py.string_dtype()
    f.create_dataset("ground_motions", data=records, **checked)
    f.create_dataset("record_ids", data=np.array(spec.records, dtype=object), dtype=text)
    f.attrs["record_metadata"] = json.dumps(metadata)
    f.create_dataset("structures", data=structures, **checked)
    f.create_dataset("structure_ids", data=np.array([s["id"] for s in spec.structures], dtype=object), dtype=text)
    group = f.create_group("inputs")
    for name, values in inputs.items():
        group.create_dataset(name, data=values, **checked)
    f.create_dataset("pga_g", data=np.asarray(spec.pga_g, dtype=np.float64), **checked)
    for split in SPLITS:
        g = f.create_group(split)
        n = len(cells[split])
        g.create_dataset("cells", data=cells[split], **checked)
        n_responses = responses[split].shape[2]
        g.create_dataset("responses", data=responses[split], chunks=(max(1, min(n, 64)), spec.n_steps, n_responses),
                         maxshape=(None, spec.n_steps, n_responses), **checked)  # maxshape: a split may be empty
        g.create_dataset("status", data=status[split], **checked)
        g.create_dataset("reason", data=np.asarray(reason[split], dtype=object), dtype=text)
        g.create_dataset("valid_steps", data=valid_steps(responses[split]), **checked)


