"""Find or build a dataset: one writer at a time, resumable, published only when complete.

One writer per dataset: a build holds the inter-process lock ``<case>-<preset>[-<variant>].lock``
in the data directory (`mcgru.platform.locking`), taken before the records are prepared; another process
asking for the same dataset meanwhile waits ("waiting for the build of X by pid N") and then
finds the finished file; the lock of a process that died is taken over, resuming from its saved
parts.

Builds are resumable: the simulator's results are saved every ``chunk_size`` completions (the
case config) as ``<file>.parts/part-NNNNN.npz``; an interrupted build (Ctrl-C, kill, an
exception) leaves those parts, and the next call simulates only what is missing. Every row is an
independent analysis, so the result equals an uninterrupted build (bit for bit for the SDOF
simulators; the column's OpenSees results depend in their last bits on what the worker process
analysed before, in the local pool as on a Dask cluster: README "Beyond one machine"). The HDF5 file is
composed in memory, written to ``<file>.tmp`` and renamed when complete, so a final name never
holds a partial file.
No branch on a case here: each simulator meets the contract of `mcgru.simulate.Simulator`, and
what it takes and gives (features, responses, drift) comes from its declaration. A dataset of an
older format is not read: its request is built anew, saying so.

A write that fails (a full disk, a file-size limit, an unwritable data folder) raises one
`WriteError` line naming the file, marks nothing complete (the ``.inputs`` marker, by which
`find_dataset` finds a dataset, is written last, after the verified file and its summary) and
keeps every part saved before it: the same call, once there is space, goes on from there.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import zipfile
from pathlib import Path

import h5py
import numpy as np

from mcgru.data import cases
from mcgru.data.cache.hashing import dataset_digest, input_key
from mcgru.data.cache.layout import (
    CONTENT_DIGEST_ATTR,
    FORMAT_VERSION,
    KEPT_STATUS,
    STATUS,
    content_digest,
    valid_steps,
    verify,
    write,
)
from mcgru.data.cache.paths import WriteError, resolve_data_dir, sidecar, stem, write_atomic, writing
from mcgru.data.cache.summary import summarize
from mcgru.data.cases import SPLITS, DatasetSpec
from mcgru.platform import locking
from mcgru.platform.files import replace_synced

logger = logging.getLogger("mcgru.data.cache")
SCHEDULER_ENV = "MCGRU_SCHEDULER"
"""Environment variable naming the Dask scheduler of builds not given one (any command that
builds a dataset: data, train, tune, compare)."""


def find_dataset(
    case: str,
    preset: str = "paper",
    *,
    data_dir=None,
    ground_motion_set: str = "farfield",
    fixed_structure: str | None = None,
) -> Path | None:
    """The verified dataset of a request if one exists for the current inputs, else None (fast)."""
    cases.check_request(case, preset, ground_motion_set, fixed_structure)
    key = input_key(case, preset, ground_motion_set, fixed_structure)
    name = stem(case, preset, cases.variant_name(ground_motion_set, fixed_structure))
    for marker in sorted(resolve_data_dir(data_dir).glob(f"{name}-*.h5.inputs")):
        path = marker.with_name(marker.name.removesuffix(".inputs"))
        if marker.read_text().strip() == key and path.is_file():
            problem = verify(path)
            if problem is None:
                return path
            logger.debug("dataset %s is damaged: %s", path, problem)  # find_or_build rebuilds it, saying so
    return None


def build_dataset(case: str, preset: str = "paper", **options) -> Path:
    """Find or build (resuming) the dataset of a case -> path of its HDF5 file; ``options`` are
    those of `find_or_build`."""
    return find_or_build(case, preset, **options)[0]


def find_or_build(
    case: str,
    preset: str = "paper",
    *,
    data_dir=None,
    ground_motion_set: str = "farfield",
    fixed_structure: str | None = None,
    progress: bool = True,
    on_chunk=None,
    scheduler=None,
) -> tuple[Path, bool]:
    """Find or build (resuming) the dataset of a case -> (path of its HDF5 file, built now).

    Args:
        case: a name in `cases.CASES`.
        preset: a name in `cases.PRESETS`.
        data_dir: where datasets live (see `resolve_data_dir`).
        ground_motion_set: one of `cases.GROUND_MOTION_SETS`; not "farfield" = the
            out-of-distribution test dataset (test split only, see `mcgru.data.cases`).
        fixed_structure: a name of the case's ``fixed_structures`` or None.
        progress: show a tqdm progress bar while simulating.
        on_chunk: called as ``on_chunk(analyses_saved, analyses_total)`` after each saved
            part; an exception it raises interrupts the build like Ctrl-C (it stays resumable).
        scheduler: a Dask distributed scheduler (``tcp://host:8786``, or a `distributed.Client`)
            that runs the analyses of a simulator that can be distributed (the column); None:
            ``$MCGRU_SCHEDULER`` if set, else a local pool. Where the analyses run does not
            enter the dataset's hash: the results are the same (up to the last bits, which
            the column's OpenSees analyses never guarantee, even in the local pool).

    Raises:
        ValueError: unknown names (listing the valid choices), before any work.
        WriteError: a file could not be written (module docstring); a later call resumes.
    """
    found = find_dataset(case, preset, data_dir=data_dir, ground_motion_set=ground_motion_set,
                         fixed_structure=fixed_structure)
    if found is not None:
        return found, False
    directory = resolve_data_dir(data_dir)
    with writing(directory, "the data folder"):
        directory.mkdir(parents=True, exist_ok=True)
    name = stem(case, preset, cases.variant_name(ground_motion_set, fixed_structure))
    # one writer per dataset: another process asking for it waits here, then finds the finished file
    lock = directory / f"{name}.lock"
    with locking.exclusive(lock, f"the build of {name} in {directory}", log=logger) as stale:
        found = find_dataset(case, preset, data_dir=data_dir, ground_motion_set=ground_motion_set,
                             fixed_structure=fixed_structure)
        if found is not None:
            return found, False
        return _build(case, preset, directory, ground_motion_set, fixed_structure, progress, on_chunk, stale,
                      scheduler or os.environ.get(SCHEDULER_ENV) or None)


def _build(case, preset, directory, ground_motion_set, fixed_structure, progress, on_chunk, stale,
           scheduler=None):
    """`find_or_build` under the dataset's lock: resolve the dataset in full (records, hash);
    reuse a verified file of that hash, else build it, resuming saved parts. `stale` is the
    owner record of a process that died holding the lock (None normally)."""
    key = input_key(case, preset, ground_motion_set, fixed_structure)
    spec = cases.resolve(case, preset, ground_motion_set=ground_motion_set, fixed_structure=fixed_structure)
    records, metadata = _load_records(spec)
    digest, inputs_json = dataset_digest(spec, records)
    path = directory / f"{stem(case, preset, spec.variant)}-{digest[:12]}.h5"
    if path.exists():
        problem = verify(path)
        if problem is None:
            _publish(path, key)  # e.g. a build whose disk filled up after the file was complete
            return path, False
        logger.warning("dataset %s cannot be used: %s; rebuilding it", path, problem)
        path.unlink()
    if stale is not None:
        logger.warning("taking over the build of %s from %s, which stopped without finishing; "
                       "resuming from its saved parts", path.name, locking.describe(stale))
    _announce_older_formats(directory, stem(case, preset, spec.variant))

    features, inputs = _structure_inputs(spec)
    cells = _cells(spec)
    responses, status, reason = _simulate_resumable(
        spec, records, inputs, cells, sidecar(path, ".parts"), progress, on_chunk, scheduler
    )
    # composed in memory (HDF5's core driver) and written to the disk in one plain write, so a
    # full disk is one OSError here, not HDF5 failing to flush half a file
    with h5py.File(path.name, "w", driver="core", backing_store=False) as f:
        write(f, spec, records, metadata, features, inputs, cells, responses, status, reason)
        f.attrs.update(hash=digest, inputs=inputs_json, format=FORMAT_VERSION, case=case, preset=preset,
                       variant=spec.variant, dt=spec.dt, n_steps=spec.n_steps,
                       signature=json.dumps(cases.signature(case).to_dict()))
        if spec.truncation_drift is not None:
            f.attrs["truncation_drift"] = spec.truncation_drift
        f.attrs["complete"] = True
        f.attrs[CONTENT_DIGEST_ATTR] = content_digest(f)  # last: it covers everything above
        f.flush()
        image = f.id.get_file_image()
    tmp = sidecar(path, ".tmp")
    with writing(path, "the dataset", partial=tmp,
                 then=f"its analyses are saved in {sidecar(path, '.parts')}: make space and run it again to finish"):
        tmp.write_bytes(image)
        replace_synced(tmp, path)  # on the disk before it gets its final name, the name on it after
    _publish(path, key)
    return path, True


def _publish(path: Path, key: str) -> None:
    """Make the verified dataset `path` findable: its summary (unless there), then the
    ``.inputs`` marker holding `key` (last: `find_dataset` looks for it); its parts removed."""
    summary = sidecar(path, ".summary.json")
    if not summary.is_file():
        write_atomic(summary, json.dumps(summarize(path), indent=1))
    write_atomic(sidecar(path, ".inputs"), key)
    shutil.rmtree(sidecar(path, ".parts"), ignore_errors=True)


def _load_records(spec: DatasetSpec) -> tuple[np.ndarray, list[dict]]:
    """Unit-PGA records [n_gm, T] (m/s²) and their metadata, in ``spec.records`` order."""
    from mcgru.data import groundmotions

    rows, metadata = {}, {}
    for name in sorted({record_id.split("/")[0] for record_id in spec.records}):
        prepared = groundmotions.load_set(name)
        for i, record_id in enumerate(prepared.ids):
            rows[record_id], metadata[record_id] = prepared.acceleration[i], prepared.metadata[i]
    records = np.stack([rows[r] for r in spec.records]) if spec.records else np.zeros((0, spec.n_steps))
    return np.ascontiguousarray(records, dtype=np.float64), [metadata[r] for r in spec.records]


def _announce_older_formats(directory: Path, name: str) -> None:
    """Say which datasets of this request are of an older format (they are not read any more)."""
    for old in sorted(directory.glob(f"{name}-*.h5")):
        try:
            with h5py.File(old, "r") as f:
                version = f.attrs.get("format")
        except OSError:
            continue
        if version != FORMAT_VERSION:
            logger.warning("dataset %s has the format %s of an older mcgru (now %s): building it anew; "
                           "the old file is not used any more (delete it)", old, version, FORMAT_VERSION)


def _structure_inputs(spec: DatasetSpec) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The network's features [n_s, F] from the simulator's ``derive``, and the simulator's
    inputs {name: [n_s]} (all of them: the simulation needs them)."""
    simulator = spec.simulator_contract()
    inputs = {name: np.array([s[name] for s in spec.structures], dtype=np.float64)
              for name in simulator.input_names}
    return simulator.features_of(inputs, spec.simulator_params), inputs


def _cells(spec: DatasetSpec) -> dict[str, np.ndarray]:
    """Index triples (structure, record, PGA) [n, 3] int32 per split, structure-major."""
    out = {}
    for split in SPLITS:
        s_idx, r_idx = spec.splits[split]["structures"], spec.splits[split]["records"]
        grid = np.array([(s, r, p) for s in s_idx for r in r_idx for p in range(len(spec.pga_g))], dtype=np.int32)
        out[split] = grid.reshape(-1, 3)
    return out


def _checked(spec, responses, status, reason, lengths):
    """Simulated rows as stored: float32 responses [n, T, R] (NaN after each row's valid steps),
    status and reason [n].

    "ok" rows must be finite and "collapsed" rows a finite prefix (else they become "failed");
    both are then cut at the first step whose largest |drift| (the simulator's declared drifts,
    with ``lengths`` {length input: [n]}) passes ``truncation_drift`` (unused when the case has
    no truncation drift). "failed" and "timeout" rows are NaN.
    """
    responses = np.array(responses, dtype=np.float32)
    status, reason = np.array(status, dtype=object), np.array(reason, dtype=object)
    unknown = set(status) - set(STATUS)
    if unknown:
        raise ValueError(f"simulator {spec.simulator} returned unknown statuses {sorted(unknown)}; valid: {STATUS}")
    prefix = valid_steps(responses)
    complete = prefix == responses.shape[1]
    finite_after = np.array([np.isfinite(row[n:]).any() for row, n in zip(responses, prefix)], dtype=bool)
    broken = ((status == "ok") & ~complete) | ((status == "collapsed") & ((prefix == 0) | finite_after))
    status[broken], reason[broken] = "failed", "non-finite response"
    keep = np.isin(status, KEPT_STATUS)
    if spec.truncation_drift is not None:
        drifts = spec.simulator_contract().signature().drift_histories(responses, lengths)  # [n, T, D]
        beyond = (np.abs(drifts) > spec.truncation_drift).any(axis=2)
        first = np.where(beyond.any(axis=1), np.argmax(beyond, axis=1), responses.shape[1])
        prefix = np.minimum(prefix, first)
    steps = np.arange(responses.shape[1])
    responses[~keep[:, None] | (steps >= prefix[:, None])] = np.nan
    return responses, status.astype(str), reason.astype(str)


def _ground_motions(spec, records, cells):
    """Ground accelerations [n, T] (m/s²) of index triples [n, 3]: unit records (at 1 g) x PGA (g)."""
    return records[cells[:, 1]] * np.asarray(spec.pga_g)[cells[:, 2], None]


PART_NAME = re.compile(r"part-(\d{5,})\.npz")
"""A saved part's name, ``part-NNNNN.npz``; anything else in the parts folder is a write that
did not finish (``part-NNNNN.npz.tmp``, or an earlier mcgru's ``part-NNNNN.tmp.npz``)."""


def _parts(parts_dir: Path) -> dict[int, Path]:
    """The saved parts {number: path}; the unfinished writes beside them are removed."""
    parts = {}
    for path in parts_dir.glob("part-*"):
        if (match := PART_NAME.fullmatch(path.name)) is not None:
            parts[int(match.group(1))] = path
        else:
            path.unlink(missing_ok=True)
    return dict(sorted(parts.items()))


def _load_parts(parts_dir: Path, n_rows: int) -> dict[int, tuple]:
    """Saved analyses {row: (responses [T, R], status, reason)}; unreadable parts are dropped."""
    saved = {}
    for part in _parts(parts_dir).values():
        try:
            with np.load(part) as data:
                rows, disp, status, reason = data["rows"], data["responses"], data["status"], data["reason"]
            if rows.min() < 0 or rows.max() >= n_rows or not len(rows) == len(disp) == len(status) == len(reason):
                raise ValueError("rows outside the dataset")
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as err:
            logger.warning("dropping unreadable partial result %s (%s)", part, err)
            part.unlink()
            continue
        saved.update({int(r): (disp[i], str(status[i]), str(reason[i])) for i, r in enumerate(rows)})
    return saved


def _simulate_resumable(spec, records, inputs, cells, parts_dir, progress, on_chunk, scheduler=None):
    """Simulate every triple, saving results in parts; reuse the parts of an interrupted run.

    The simulator's ``simulate_iter`` runs every missing analysis; each ``spec.chunk_size``
    completions (and, on any interruption, those already finished) are saved as a part.
    Returns per split: responses [n, T, R] float32, status codes [n] int8, reasons [n].
    """
    from tqdm.auto import tqdm

    everything = np.concatenate([cells[s] for s in SPLITS])
    split_of = np.concatenate([np.full(len(cells[s]), i, dtype=np.int8) for i, s in enumerate(SPLITS)])
    n = len(everything)
    with writing(parts_dir, "the folder of the dataset's parts"):
        parts_dir.mkdir(parents=True, exist_ok=True)
    saved = _load_parts(parts_dir, n)
    bar = tqdm(total=n, initial=len(saved), desc=f"simulating {spec.case} {spec.preset}", unit="analysis",
               disable=not progress)

    next_number = iter(range(max(_parts(parts_dir), default=-1) + 1, 10**9))

    signature = spec.simulator_contract().signature()

    def save(rows, responses, status, reason):
        rows = np.asarray(rows, dtype=np.int64)
        lengths = {d.length: inputs[d.length][everything[rows, 0]] for d in signature.drifts}
        responses, status, reason = _checked(spec, responses, status, reason, lengths)
        part = parts_dir / f"part-{next(next_number):05d}.npz"
        tmp = part.with_name(part.name + ".tmp")
        with writing(part, "a part of the dataset", partial=tmp,
                     then=f"{len(saved)} of {n} analyses are saved: make space and run it again to resume"):
            with open(tmp, "wb") as file:
                np.savez(file, rows=rows, responses=responses, status=status, reason=reason)
            os.replace(tmp, part)
        saved.update({int(r): (responses[i], status[i], reason[i]) for i, r in enumerate(rows)})
        bar.update(len(rows))
        if on_chunk is not None:
            on_chunk(len(saved), n)

    try:
        missing = np.array([r for r in range(n) if r not in saved], dtype=np.int64)
        if len(missing):
            _simulate_missing(spec, records, inputs, everything[missing], missing, save, scheduler)
    except WriteError:
        raise  # its one line says what is saved
    except BaseException:
        logger.warning("build of %s %s interrupted with %d of %d analyses saved in %s; run it again to resume",
                       spec.case, spec.preset, len(saved), n, parts_dir)
        raise
    finally:
        bar.close()
    n_responses = len(spec.simulator_contract().responses)
    responses = (np.stack([saved[r][0] for r in range(n)]) if n
                 else np.zeros((0, spec.n_steps, n_responses), np.float32))
    codes = np.array([STATUS.index(saved[r][1]) for r in range(n)], dtype=np.int8)
    reason = np.array([saved[r][2] for r in range(n)], dtype=object)
    return ({s: responses[split_of == i] for i, s in enumerate(SPLITS)},
            {s: codes[split_of == i] for i, s in enumerate(SPLITS)},
            {s: reason[split_of == i] for i, s in enumerate(SPLITS)})


def _simulate_missing(spec, records, inputs, triples, rows, save, scheduler=None):
    """Run the analyses of ``triples`` [m, 3] (dataset rows ``rows`` [m]) through the
    simulator's ``simulate_iter`` (on ``scheduler``'s cluster when the simulator can be
    distributed), saving every ``spec.chunk_size`` completions and, on any interruption, those
    already finished."""
    s = triples[:, 0]
    simulator = spec.simulator_contract()
    where = {}
    if scheduler is not None and simulator.distributed:
        where = {"scheduler": scheduler}
        logger.info("running %d %s analyses on the Dask scheduler %s", len(rows), simulator.name, scheduler)
    elif scheduler is not None:
        logger.info("%s is vectorised: it runs in this process, not on %s", simulator.name, scheduler)
    results = simulator.simulate_iter(
        _ground_motions(spec, records, triples), spec.dt, **{k: v[s] for k, v in inputs.items()},
        **spec.simulator_params, **where)
    buffer = []

    def flush():
        if buffer:
            done, responses, status, reason = zip(*buffer)
            buffer.clear()
            save(done, np.stack(responses), status, reason)

    try:
        for local, responses, status, reason in results:
            buffer.append((rows[local], simulator.as_responses(responses, status, spec.n_steps), status, reason))
            if len(buffer) >= spec.chunk_size:
                flush()
    finally:
        if hasattr(results, "close"):
            results.close()
        flush()
