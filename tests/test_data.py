"""Case configs, the HDF5 dataset cache, Scalers, the CaseDataModule and `mcgru data` / `mcgru simulate`.

Everything runs on smoke presets in temporary data directories.
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import re
import resource
import shutil
import signal
import subprocess
import sys

import disk_events as disk
import h5py
import numpy as np
import pytest
import torch
from scipy.signal import lsim

from mcgru.cli import main
from mcgru.data import Scalers, build_dataset, cache, cases, groundmotions
from mcgru.platform import resources
from mcgru.simulate import linear
from mcgru.surrogate import CaseDataModule
from mcgru.units import G

SMOKE_COUNTS = {"train": 8, "val": 4, "test": 8}  # configs/cases/linear.yaml, smoke preset


def lsim_response(unit_record, pga_g, mass, stiffness, zeta=0.05, dt=0.02):
    """Independent reference: scipy's state-space lsim of m x'' + c x' + k x = -m a_g (linear input)."""
    omega = math.sqrt(stiffness / mass)
    a = [[0.0, 1.0], [-(omega**2), -2 * zeta * omega]]
    t = np.arange(len(unit_record)) * dt
    _, x, _ = lsim((a, [[0.0], [-1.0]], [[1.0, 0.0]], [[0.0]]), unit_record * pga_g, t)
    return x


@pytest.fixture(scope="module")
def smoke_dir(tmp_path_factory):
    """A data directory holding the linear smoke dataset."""
    directory = tmp_path_factory.mktemp("data")
    build_dataset("linear", "smoke", data_dir=directory, progress=False)
    return directory


@pytest.fixture(scope="module")
def smoke_dm(smoke_dir):
    dm = CaseDataModule("linear", preset="smoke", data_dir=smoke_dir, batch_size=5)
    dm.prepare_data()
    dm.setup("fit")
    return dm


def count_simulated_rows(monkeypatch) -> list[int]:
    """The list to which every later call of the linear simulator appends its count of analyses."""
    rows = []
    original = linear.simulate

    def counting(ground, *args, **kwargs):
        rows.append(len(ground))
        return original(ground, *args, **kwargs)

    monkeypatch.setattr(linear, "simulate", counting)
    return rows


def _no_simulation(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("the simulator ran although the dataset exists")

    monkeypatch.setattr(linear, "simulate", refuse)


# --- case definitions -----------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["linear", "bouc_wen"])
def test_paper_preset_has_the_papers_sample_counts(case):
    spec = cases.resolve(case, "paper")
    assert spec.sample_counts() == {"train": 2500, "val": 5120, "test": 1920}
    assert [len(spec.splits[s]["structures"]) for s in cases.SPLITS] == [25, 64, 64]
    assert [len(spec.splits[s]["records"]) for s in cases.SPLITS] == [20, 16, 6]
    assert spec.pga_g == (0.2, 0.4, 0.6, 0.8, 1.0)
    records = [set(spec.splits[s]["records"]) for s in cases.SPLITS]
    assert not (records[0] & records[1] or records[0] & records[2] or records[1] & records[2])


def test_column_paper_preset_counts_and_fixed_baselines():
    assert cases.resolve("column", "paper").sample_counts() == {"train": 3000, "val": 240, "test": 150}
    column = cases.resolve("column", "paper", fixed_structure="baseline")
    assert column.structures == ({"id": "test/2", "height": 2.1, "axial_ratio": 0.65},)
    bouc_wen = cases.resolve("bouc_wen", "paper", fixed_structure="baseline")
    assert bouc_wen.structures == ({"id": "table2/53", "mass": 220.0, "stiffness": 90000.0},)
    assert bouc_wen.sample_counts() == {"train": 100, "val": 80, "test": 30}


def test_structure_tables_are_the_papers_in_si_units():
    tables = cases.load_structure_tables("sdof")
    assert [len(tables["table1"]), len(tables["table2"])] == [25, 64]
    for table, (m_range, k_range) in {"table1": ((120, 240), (30e3, 65e3)),
                                      "table2": ((80, 300), (20e3, 100e3))}.items():
        rows = tables[table]
        assert (min(r["mass"] for r in rows), max(r["mass"] for r in rows)) == m_range
        assert (min(r["stiffness"] for r in rows), max(r["stiffness"] for r in rows)) == k_range
        for row in rows:  # the printed natural frequency is sqrt(k/m)/2pi, rounded to 0.01 Hz
            assert abs(math.sqrt(row["stiffness"] / row["mass"]) / (2 * math.pi) - row["frequency_Hz"]) <= 0.0101


@pytest.mark.parametrize(
    "kwargs, named",
    [
        ({"case": "shear_frame"}, "linear, bouc_wen, column"),
        ({"case": "linear", "preset": "huge"}, "paper.*quick.*smoke"),
        ({"case": "linear", "preset": "smoke", "fixed_structure": "table9"}, "baseline"),
        ({"case": "linear", "preset": "smoke", "ground_motion_set": "mars"}, "nearfield_pulse"),
    ],
)
def test_unknown_names_raise_listing_the_valid_choices(kwargs, named, tmp_path):
    with pytest.raises(ValueError, match=named):
        build_dataset(**kwargs, data_dir=tmp_path)
    with pytest.raises(ValueError, match=named):
        CaseDataModule(**kwargs, data_dir=tmp_path)
    assert not any(tmp_path.iterdir())  # nothing was built


@pytest.mark.parametrize(
    "edit, key",
    [
        (("pga_g: [0.2, 0.4, 0.6, 0.8, 1.0]", "pga_g: [0.2, -1]"), "pga_g"),
        (("val: [1, 8, 19,", "val: [1, 99, 19,"), "presets.quick.structures.val"),
        (("name: linear ", "name: shear_frame "), "simulator.name"),
        (("baseline: table2/53", "baseline: table2/65"), "fixed_structures.baseline"),
    ],
)
def test_bad_case_config_names_the_key(edit, key, tmp_path, monkeypatch):
    configs = tmp_path / "configs"
    shutil.copytree(resources.CONFIG_DIR, configs)
    config = configs / "cases" / "linear.yaml"
    assert edit[0] in config.read_text()
    config.write_text(config.read_text().replace(*edit))
    monkeypatch.setattr(resources, "CONFIG_DIR", configs)
    cases.load_case.cache_clear()
    try:
        with pytest.raises(ValueError, match=re.escape(f"linear.yaml: {key}")):
            cases.load_case("linear")
    finally:
        cases.load_case.cache_clear()


# --- the cache --------------------------------------------------------------------------------------


def test_smoke_build_is_found_again_without_simulating(smoke_dir, monkeypatch):
    path = build_dataset("linear", "smoke", data_dir=smoke_dir)
    assert path.parent == smoke_dir and path.name.startswith("linear-smoke-") and path.suffix == ".h5"
    _no_simulation(monkeypatch)
    assert cache.find_or_build("linear", "smoke", data_dir=smoke_dir) == (path, False)
    monkeypatch.setenv(cache.DATA_DIR_ENV, str(smoke_dir))
    assert build_dataset("linear", "smoke") == path
    with h5py.File(path) as f:
        assert f.attrs["complete"] and f["ground_motions"].shape == (6, 1500)
        assert {s: f[s]["cells"].shape[0] for s in cases.SPLITS} == SMOKE_COUNTS
        assert f["train"]["responses"].dtype == np.float32


def test_summary_reports_each_structure_from_the_data(smoke_dir):
    path = build_dataset("linear", "smoke", data_dir=smoke_dir)
    summary = cache.load_summary(path)
    assert path.with_name(path.name + ".summary.json").is_file()
    assert {k: v["samples"] for k, v in summary["splits"].items()} == SMOKE_COUNTS
    test_rows = [s for s in summary["structures"] if s["split"] == "test"]
    assert [s["structure"] for s in test_rows] == ["table2/8", "table2/53"]
    with h5py.File(path) as f:
        cells, responses = f["test"]["cells"][...], f["test"]["responses"][...]
    soft = cells[:, 0] == cells[0, 0]
    peaks = np.abs(responses[soft, :, 0]).max(axis=1)
    assert test_rows[0]["peak"] == {"displacement": pytest.approx([peaks.min(), peaks.max()])}
    assert test_rows[0]["analyses"] == test_rows[0]["ok"] == 4
    assert test_rows[0]["inputs"] == test_rows[0]["features"] == {"mass": 300.0, "stiffness": 20e3}
    assert "peak_drift_pct" not in test_rows[0] and summary["signature"]["simulator"] == "linear"
    printed = cache.format_summary(summary)
    assert "table2/53" in printed and "mass kg" in printed and "peak displacement m" in printed


def test_changed_parameter_makes_a_new_dataset_and_a_comment_does_not(tmp_path, monkeypatch):
    configs = tmp_path / "configs"
    shutil.copytree(resources.CONFIG_DIR, configs)
    monkeypatch.setattr(resources, "CONFIG_DIR", configs)
    for cached in (cases.load_case, cases.load_structure_tables):
        cached.cache_clear()
        monkeypatch.setattr(cases, cached.__name__, cached)
    try:
        first = build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
        config = configs / "cases" / "linear.yaml"
        config.write_text(config.read_text() + "# a comment changes no data\n")
        cases.load_case.cache_clear()
        with monkeypatch.context() as patch:
            _no_simulation(patch)
            assert build_dataset("linear", "smoke", data_dir=tmp_path) == first
        config.write_text(config.read_text().replace("damping_ratio: 0.05", "damping_ratio: 0.10"))
        cases.load_case.cache_clear()
        second = build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
    finally:
        cases.load_case.cache_clear()
        cases.load_structure_tables.cache_clear()
    assert second != first and second.exists() and first.exists()
    with h5py.File(first) as a, h5py.File(second) as b:
        assert np.abs(b["test"]["responses"][...]).max() < np.abs(a["test"]["responses"][...]).max()


def _flip_response_byte(path):
    with h5py.File(path) as f:
        offset = f["val"]["responses"].id.get_chunk_info(0).byte_offset + 100
    with open(path, "r+b") as raw:
        raw.seek(offset)
        byte = raw.read(1)
        raw.seek(offset)
        raw.write(bytes([byte[0] ^ 0xFF]))


@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_damaged_file_is_detected_and_rebuilt(tmp_path, damage, caplog):
    path = build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
    with h5py.File(path) as f:
        original = f["val"]["responses"][...]
    if damage == "truncate":
        with open(path, "r+b") as raw:
            raw.truncate(path.stat().st_size // 2)
    else:
        _flip_response_byte(path)
    assert cache.verify(path) is not None
    with caplog.at_level(logging.WARNING, logger="mcgru.data.cache"):
        rebuilt, built = cache.find_or_build("linear", "smoke", data_dir=tmp_path, progress=False)
    assert built and rebuilt == path and cache.verify(path) is None
    assert str(path) in caplog.text
    with h5py.File(path) as f:
        np.testing.assert_array_equal(f["val"]["responses"][...], original)


def _edit_record_id(f):
    f["record_ids"][0] = "farfield/99z"


def _edit_metadata(f):
    f.attrs["record_metadata"] = f.attrs["record_metadata"].replace("Northridge", "Northbridge", 1)


def _zero_ground_motions(f):  # what two unlocked builds once left, marked complete
    f["ground_motions"][...] = 0.0


def _edit_reason(f):
    f["val"]["reason"][1] = "collapsed?"


@pytest.mark.parametrize("edit", [_edit_record_id, _edit_metadata, _zero_ground_motions, _edit_reason])
def test_any_edited_field_fails_verification(smoke_dir, tmp_path, edit):
    """The content checksum covers every dataset, string and attribute, not only the arrays."""
    original = build_dataset("linear", "smoke", data_dir=smoke_dir)
    path = tmp_path / original.name
    shutil.copy(original, path)
    assert cache.verify(path) is None
    with h5py.File(path, "r+") as f:
        edit(f)
    assert "contents differ from those written" in cache.verify(path)


def test_the_checksum_covers_datasets_it_does_not_name(smoke_dir, tmp_path):
    """A dataset a later layout adds is covered without changes to `verify` (the checksum walks
    the HDF5 tree); a file without the checksum (an older mcgru's) is not trusted."""
    path = tmp_path / build_dataset("linear", "smoke", data_dir=smoke_dir).name
    shutil.copy(smoke_dir / path.name, path)
    with h5py.File(path, "r+") as f:
        f["test"].create_dataset("added_later", data=np.full(8, 1500, dtype=np.int32))
        f["test"]["added_later"].attrs["unit"] = "steps"
        f.attrs[cache.CONTENT_DIGEST_ATTR] = cache.content_digest(f)
    assert cache.verify(path) is None
    with h5py.File(path, "r+") as f:
        f["test"]["added_later"].attrs["unit"] = "samples"
    assert "contents differ" in cache.verify(path)
    with h5py.File(path, "r+") as f:
        del f.attrs[cache.CONTENT_DIGEST_ATTR]
    assert "no content checksum" in cache.verify(path)


def test_an_edited_dataset_is_rebuilt(tmp_path, caplog):
    path = build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
    with h5py.File(path, "r+") as f:
        f["record_ids"][0] = "farfield/99z"
    with caplog.at_level(logging.WARNING, logger="mcgru.data.cache"):
        rebuilt, built = cache.find_or_build("linear", "smoke", data_dir=tmp_path, progress=False)
    assert built and rebuilt == path and cache.verify(path) is None
    assert f"dataset {path} cannot be used: its contents differ" in caplog.text
    with h5py.File(path) as f:
        assert f["record_ids"].asstr()[0] != "farfield/99z"


def test_a_dataset_of_an_older_format_is_built_anew_saying_so(tmp_path, caplog):
    path = build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
    old = path.with_name("linear-smoke-0123456789ab.h5")
    path.rename(old)
    for suffix in (".inputs", ".summary.json"):
        path.with_name(path.name + suffix).unlink()
    with h5py.File(old, "r+") as f:
        f.attrs["format"] = "2"
    assert "has the dataset format 2" in cache.verify(old)
    with caplog.at_level(logging.WARNING, logger="mcgru.data.cache"):
        rebuilt, built = cache.find_or_build("linear", "smoke", data_dir=tmp_path, progress=False)
    assert built and rebuilt == path and cache.verify(path) is None
    assert f"dataset {old} has the format 2 of an older mcgru (now {cache.FORMAT_VERSION})" in caplog.text


@pytest.mark.parametrize("interruption", [KeyboardInterrupt, RuntimeError])
def test_interrupted_build_resumes_to_the_same_data(tmp_path, monkeypatch, interruption):
    clean = build_dataset("linear", "smoke", data_dir=tmp_path / "clean", progress=False)

    def stop_after_two_chunks(saved, total):
        if saved >= 8:  # smoke chunks hold 4 analyses
            raise interruption("stop")

    with pytest.raises(interruption):
        build_dataset("linear", "smoke", data_dir=tmp_path / "resumed", progress=False, on_chunk=stop_after_two_chunks)
    assert not list((tmp_path / "resumed").glob("*.h5"))  # no partial file under the final name
    assert len(list((tmp_path / "resumed").glob("*.parts/part-*.npz"))) == 2

    simulated_rows = count_simulated_rows(monkeypatch)
    resumed = build_dataset("linear", "smoke", data_dir=tmp_path / "resumed", progress=False)
    assert sum(simulated_rows) == 20 - 8
    assert resumed.name == clean.name and not list((tmp_path / "resumed").glob("*.parts"))
    with h5py.File(clean) as a, h5py.File(resumed) as b:
        for split in cases.SPLITS:
            for name in ("cells", "responses", "status"):
                np.testing.assert_array_equal(a[split][name][...], b[split][name][...])


def _mcgru_data(data_dir, file_size_limit: int | None = None) -> subprocess.CompletedProcess:
    """`mcgru data linear --preset smoke --data-dir DATA_DIR` in a process of its own whose
    files may not grow past `file_size_limit` bytes (RLIMIT_FSIZE with SIGXFSZ ignored: a write
    past it fails with EFBIG, as one on a full disk fails with ENOSPC; no privileges needed)."""
    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (file_size_limit, file_size_limit))

    return subprocess.run(
        [sys.executable, "-m", "mcgru", "data", "linear", "--preset", "smoke", "--data-dir", str(data_dir)],
        capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"},
        preexec_fn=limit if file_size_limit else None)


@pytest.mark.parametrize("file_size_limit, failing, parts_kept", [
    (10_000, "a part of the dataset", 0),  # the first saved part (~24 kB) is too large
    (80_000, "the dataset", 5),  # every part fits, the HDF5 file (~150 kB) does not
])
def test_a_build_on_a_full_disk_says_which_file_marks_nothing_and_resumes(
        smoke_dir, tmp_path, monkeypatch, file_size_limit, failing, parts_kept):
    finished = build_dataset("linear", "smoke", data_dir=smoke_dir)
    data_dir = tmp_path / "data"
    failed = _mcgru_data(data_dir, file_size_limit)
    assert failed.returncode == 1 and "Traceback" not in failed.stderr, failed.stderr
    line = failed.stderr.strip().splitlines()[-1]
    assert line.startswith(f"mcgru data: error: cannot write {failing} {data_dir}/") and "File too large" in line
    assert "run it again" in line and (finished.name in line if failing == "the dataset" else "/part-00000.npz" in line)
    # nothing looks complete: no dataset under its name, no marker, no summary, no partial file left
    assert cache.find_dataset("linear", "smoke", data_dir=data_dir) is None
    assert sorted(p.name for p in data_dir.iterdir() if not p.name.startswith(("linear-smoke.lock", "."))) == [
        finished.name + ".parts"]
    assert len(list((data_dir / (finished.name + ".parts")).iterdir())) == parts_kept

    simulated_rows = count_simulated_rows(monkeypatch)
    resumed = build_dataset("linear", "smoke", data_dir=data_dir, progress=False)  # space is back
    assert sum(simulated_rows) == 20 - 4 * parts_kept  # the saved parts are not simulated again
    assert resumed.name == finished.name and cache.verify(resumed) is None
    assert cache.find_dataset("linear", "smoke", data_dir=data_dir) == resumed
    assert {**cache.load_summary(resumed), "file": None} == {**cache.load_summary(finished), "file": None}
    with h5py.File(finished) as a, h5py.File(resumed) as b:
        for split in cases.SPLITS:
            np.testing.assert_array_equal(a[split]["responses"][...], b[split]["responses"][...])


def test_the_dataset_its_summary_and_its_marker_are_synced_around_their_renames(tmp_path, monkeypatch):
    events = disk.record(monkeypatch)
    path = build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
    for written in (path, path.with_name(path.name + ".summary.json"), path.with_name(path.name + ".inputs")):
        assert disk.synced_in_order(events, written), (written.name, events)
    events.clear()
    marker = tmp_path / "marker.inputs"
    cache.paths.write_atomic(marker, "key")
    assert disk.synced_in_order(events, marker) and marker.read_text() == "key", events


def test_an_unwritable_data_folder_is_one_line_naming_it_for_data_and_train(tmp_path, capsys):
    """The data folder lies under a regular file (as root, a read-only folder would still be
    written): `mcgru data` and the dataset build of `mcgru train` fail in one line naming it,
    before a run is opened."""
    (tmp_path / "file").write_text("not a folder")
    data_dir = tmp_path / "file" / "sub"
    expected = f"cannot write the data folder {data_dir}: Not a directory"
    assert main(["data", "linear", "--preset", "smoke", "--data-dir", str(data_dir)]) == 1
    assert capsys.readouterr().err.strip() == f"mcgru data: error: {expected}"
    store = tmp_path / "mlruns" / "mlflow.db"
    assert main(["train", "linear", "--preset", "smoke", "--set", f"data.data_dir={data_dir}",
                 "--set", f"tracking.tracking_uri=sqlite:///{store}"]) == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"mcgru train: error: {expected}"
    from mlflow import MlflowClient

    client = MlflowClient(f"sqlite:///{store}")
    assert not client.search_runs([e.experiment_id for e in client.search_experiments()])  # no run opened


def test_failed_analyses_are_recorded_and_excluded_not_zero_filled(tmp_path, monkeypatch, caplog):
    original = linear.simulate

    def blow_up_soft_structures(ground, dt, mass, stiffness, **kwargs):
        x = original(ground, dt, mass, stiffness, **kwargs)
        x[np.asarray(stiffness) < 25e3] = np.inf  # table2/8 (20 kN/m) "diverges"
        return x

    monkeypatch.setattr(linear, "simulate", blow_up_soft_structures)
    path = build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
    with h5py.File(path) as f:
        status, reason = f["test"]["status"][...], f["test"]["reason"].asstr()[...]
        responses = f["test"]["responses"][...]
    failed = status == cache.STATUS.index("failed")
    assert failed.sum() == 4 and set(reason[failed]) == {"non-finite response"}
    assert np.isnan(responses[failed]).all() and np.isfinite(responses[~failed]).all()
    summary = cache.load_summary(path)
    assert summary["splits"]["test"] == {"samples": 8, "kept": 4, "excluded": 4}
    assert [s["failed"] for s in summary["structures"] if s["split"] == "test"] == [4, 0]
    dm = CaseDataModule("linear", preset="smoke", data_dir=tmp_path)
    with caplog.at_level(logging.WARNING, logger="mcgru.surrogate.datamodule"):
        dm.setup("test")
    assert len(dm.dataset("test")) == 4 and dm.excluded("test") == 4
    assert "4 test analyses" in caplog.text
    assert [row["name"] for row in dm.structure_table("test")] == ["table2/53"]


# --- Scalers --------------------------------------------------------------------------------------


def test_scalers_map_training_data_into_unit_range_and_invert():
    rng = np.random.default_rng(0)
    responses = rng.normal(size=(7, 50, 2)) * np.array([0.03, 3.0])  # two responses, each its own scale
    structures = np.array([[120.0, 30e3], [240.0, 65e3], [160.0, 40e3]])
    scalers = Scalers.fit(np.array([2.0, -9.5, 4.0]), structures, responses)
    normalized = scalers.normalize("response", responses)
    assert np.abs(normalized).max(axis=(0, 1)) == pytest.approx([1.0, 1.0])
    assert np.sign(normalized).tolist() == np.sign(responses).tolist()
    np.testing.assert_allclose(scalers.normalize("structure", structures),
                               [[-1.0, -1.0], [1.0, 1.0], [-1 / 3, -1 + 2 * 10 / 35]])
    assert scalers.normalize("ground_motion", np.array([9.5, 0.0]))[0] == pytest.approx(1.0)
    rebuilt = Scalers.from_state(scalers.state_dict())
    for name, x in (("response", responses), ("structure", structures)):
        np.testing.assert_allclose(rebuilt.denormalize(name, rebuilt.normalize(name, x)), x, rtol=1e-12)
        tensor = torch.tensor(x, dtype=torch.float32)
        back = rebuilt.denormalize(name, rebuilt.normalize(name, tensor))
        assert back.dtype == torch.float32
        torch.testing.assert_close(back, tensor, rtol=1e-5, atol=1e-7)


def test_log_structure_scaling_maps_the_logs_into_unit_range_and_back():
    """structure_log: log(mass), log(stiffness) min-max mapped; a log-midpoint lands on 0; a
    feature declared linear beside them keeps its linear map (any sign)."""
    columns = np.array([[77e3, 16.4e6], [231e3, 336e6]])
    scalers = Scalers.fit(np.array([1.0]), columns, np.ones((1, 3, 1)), structure_log=True)
    midpoint = np.sqrt(columns[0] * columns[1])  # geometric mean: 0 in log coordinates
    np.testing.assert_allclose(scalers.normalize("structure", np.vstack([columns, midpoint])),
                               [[-1, -1], [1, 1], [0, 0]], atol=1e-12)
    rebuilt = Scalers.from_state(scalers.state_dict())
    assert rebuilt.structure_log.all() and not Scalers.from_state(Scalers.fit(
        np.array([1.0]), columns, np.ones((1, 3, 1))).state_dict()).structure_log.any()
    x = torch.tensor([[146e3, 38e6], [250e3, 13.4e6]], dtype=torch.float64)  # test columns 1, 2
    torch.testing.assert_close(rebuilt.denormalize("structure", rebuilt.normalize("structure", x)), x)
    mixed = Scalers.fit(np.array([1.0]), np.array([[1.0, -2.0], [100.0, 2.0]]), np.ones((1, 3, 1)),
                        structure_log=[True, False])
    np.testing.assert_allclose(mixed.normalize("structure", np.array([[10.0, 0.0]])), [[0.0, 0.0]], atol=1e-12)
    back = mixed.denormalize("structure", torch.tensor([[1.0, -1.0]], dtype=torch.float64))
    torch.testing.assert_close(back, torch.tensor([[100.0, -2.0]], dtype=torch.float64))


def test_degenerate_structure_column_maps_to_zero_and_back():
    scalers = Scalers.fit(np.array([1.0]), np.array([[220.0, 90e3]]), np.ones((1, 3, 1)))
    assert scalers.normalize("structure", np.array([[220.0, 90e3]])).tolist() == [[0.0, 0.0]]
    assert scalers.denormalize("structure", torch.zeros(1, 2)).tolist() == [[220.0, 90e3]]


def test_scaler_state_survives_a_weights_only_checkpoint(tmp_path, smoke_dm):
    torch.save({"scalers": smoke_dm.scalers}, tmp_path / "c.ckpt")
    state = torch.load(tmp_path / "c.ckpt", weights_only=True)["scalers"]
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    x = torch.rand(3, 2)
    torch.testing.assert_close(Scalers.from_state(state).normalize("structure", x),
                               smoke_dm.fitted_scalers.normalize("structure", x))


# --- the DataModule -------------------------------------------------------------------------------


def test_scalers_are_fitted_on_the_training_split_only(smoke_dm, smoke_dir):
    with h5py.File(smoke_dm.dataset_path) as f:
        train_peak = np.abs(f["train"]["responses"][...]).max()
        test_peak = np.abs(f["test"]["responses"][...]).max()
    assert smoke_dm.scalers["response_scale"].item() == pytest.approx(train_peak)
    assert test_peak > train_peak  # the test split holds the softer table2/8: outside [-1, 1]
    assert smoke_dm.scalers["structure_min"].tolist() == [120.0, 30e3]
    assert smoke_dm.scalers["structure_max"].tolist() == [240.0, 65e3]
    assert smoke_dm.scalers["ground_motion_scale"].item() == pytest.approx(1.0 * G)  # max train PGA 1 g
    train = torch.cat([b["response"] for b in smoke_dm.train_dataloader()])
    assert train.abs().max().item() == pytest.approx(1.0)


def test_batches_hold_the_simulated_response_of_their_triple(smoke_dm):
    batch = next(iter(smoke_dm.test_dataloader()))
    assert set(batch) == {"ground_motion", "structure", "response", "mask", "status", "structure_id",
                          "record_id", "pga", "drift_length", "truncation_drift", "inputs"}
    assert batch["ground_motion"].shape == batch["response"].shape == batch["mask"].shape == (5, 1500, 1)
    # an SDOF case has no truncation: every step is valid, every analysis ok
    assert batch["mask"].all() and (batch["status"] == 0).all()
    assert torch.isinf(batch["truncation_drift"]).all() and batch["drift_length"].shape == (5, 0)
    assert batch["structure"].shape == (5, 2) and batch["ground_motion"].dtype == torch.float32
    assert batch["structure_id"].dtype == batch["record_id"].dtype == torch.long
    assert smoke_dm.dt == 0.02 and smoke_dm.n_steps == 1500 and smoke_dm.case == "linear"
    scalers = Scalers.from_state(smoke_dm.scalers)
    structures = {row["structure_id"]: row for row in smoke_dm.structure_table("test")}
    records = {row["record_id"]: row for row in smoke_dm.record_table("test")}
    farfield = groundmotions.load_set("farfield")
    for i in range(5):
        structure = structures[int(batch["structure_id"][i])]
        name, pga = records[int(batch["record_id"][i])]["name"], float(batch["pga"][i])
        mass, stiffness = scalers.denormalize("structure", batch["structure"][i].double()).tolist()
        assert (mass, stiffness) == pytest.approx((structure["mass"], structure["stiffness"]))
        unit = farfield.acceleration[farfield.ids.index(name)]
        ground = scalers.denormalize("ground_motion", batch["ground_motion"][i, :, 0]).numpy()
        np.testing.assert_allclose(ground, unit * pga, rtol=1e-5, atol=1e-5 * np.abs(unit * pga).max())
        expected = lsim_response(unit, pga, structure["mass"], structure["stiffness"])
        response = scalers.denormalize("response", batch["response"][i, :, 0]).numpy()
        np.testing.assert_allclose(response, expected, atol=1e-4 * np.abs(expected).max())


def test_loaders_shuffle_train_only_and_work_in_worker_processes(smoke_dm):
    val_ids = torch.cat([b["record_id"] for b in smoke_dm.val_dataloader()])
    assert val_ids.tolist() == sorted(val_ids.tolist())  # in file order
    clone = pickle.loads(pickle.dumps(smoke_dm))
    clone.num_workers = 1
    workers = next(iter(clone.val_dataloader()))
    inline = next(iter(smoke_dm.val_dataloader()))
    for key in inline:
        torch.testing.assert_close(workers[key], inline[key])
    loader = smoke_dm.train_dataloader()
    epochs = [torch.cat([b["response"][:, 500, 0] for b in loader]) for _ in range(2)]
    assert not torch.equal(epochs[0], epochs[1]) and torch.equal(epochs[0].sort().values, epochs[1].sort().values)
    again = torch.cat([b["response"][:, 500, 0] for b in smoke_dm.train_dataloader()])
    assert torch.equal(again, epochs[0])  # seeded: a new run sees the same order


def test_fixed_structure_mode_uses_one_structure_in_every_split(smoke_dir):
    dm = CaseDataModule("linear", preset="smoke", data_dir=smoke_dir, fixed_structure="baseline")
    dm.prepare_data()
    dm.setup()
    assert "-baseline-" in dm.dataset_path.name
    for split in cases.SPLITS:
        assert [(r["name"], r["mass"], r["stiffness"]) for r in dm.structure_table(split)] == [
            ("table2/53", 220.0, 90e3)]
        assert len(dm.dataset(split)) == 2 * 2  # 2 records x 2 PGAs
    batch = next(iter(dm.train_dataloader()))
    assert torch.equal(batch["structure"], torch.zeros_like(batch["structure"]))


def test_nearfield_test_split_keeps_farfield_training(smoke_dir, smoke_dm):
    dm = CaseDataModule("linear", preset="smoke", data_dir=smoke_dir, ground_motion_set="nearfield_pulse",
                        scalers=smoke_dm.scalers)
    dm.prepare_data()
    dm.setup()
    assert dm.dataset_path == smoke_dm.dataset_path and "-nearfield_pulse-" in dm.test_dataset_path.name
    assert [r["name"] for r in dm.record_table("test")] == list(groundmotions.load_set("nearfield_pulse").ids[:2])
    assert [r["name"] for r in dm.structure_table("test")] == ["table2/8", "table2/53"]
    assert len(dm.dataset("train")) == 8 and dm.scalers["response_scale"] == smoke_dm.scalers["response_scale"]


# --- command line ---------------------------------------------------------------------------------


def test_mcgru_data_prints_path_and_summary(smoke_dir, capsys):
    assert main(["data", "linear", "--preset", "smoke", "--data-dir", str(smoke_dir)]) == 0
    out = capsys.readouterr().out
    path = build_dataset("linear", "smoke", data_dir=smoke_dir)
    assert f"found {path}" in out and "train 8 (0 excluded)" in out and "table1/25" in out


def test_mcgru_simulate_writes_the_response_csv(tmp_path):
    out = tmp_path / "response.csv"
    assert main(["simulate", "linear", "--record", "farfield/12a", "--pga", "0.4", "--mass", "150",
                 "--stiffness", "38000", "--out", str(out)]) == 0
    table = np.loadtxt(out, delimiter=",", skiprows=1)
    assert out.read_text().splitlines()[0] == "time_s,ground_acceleration_m_s2,displacement_m"
    farfield = groundmotions.load_set("farfield")
    unit = farfield.acceleration[farfield.ids.index("farfield/12a")]
    np.testing.assert_allclose(table[:, 0], np.arange(1500) * 0.02)
    np.testing.assert_allclose(table[:, 1], unit * 0.4, rtol=1e-9)
    assert np.abs(table[:, 1]).max() == pytest.approx(0.4 * 9.80665)
    expected = lsim_response(unit, 0.4, 150, 38000)
    np.testing.assert_allclose(table[:, 2], expected, atol=1e-4 * np.abs(expected).max())

    at2 = groundmotions.write_at2(tmp_path / "mine.AT2", np.sin(np.arange(3000) * 0.05) * 2.0, 0.01)
    from_file = tmp_path / "from_file.csv"
    assert main(["simulate", "linear", "--record", str(at2), "--pga", "0.4", "--mass", "150",
                 "--stiffness", "38000", "--out", str(from_file)]) == 0
    user_unit = groundmotions.prepare_record(*groundmotions.read_at2(at2)[:2])
    user_table = np.loadtxt(from_file, delimiter=",", skiprows=1)
    np.testing.assert_allclose(user_table[:, 1], user_unit * 0.4, rtol=1e-9)
    expected = lsim_response(user_unit, 0.4, 150, 38000)
    np.testing.assert_allclose(user_table[:, 2], expected, atol=1e-4 * np.abs(expected).max())


@pytest.mark.parametrize(
    "argv, message",
    [
        (["column", "--mass", "100", "--stiffness", "1e5"],
         "case column (column) is given by --height, --axial-ratio (or --input NAME=VALUE), got --mass, --stiffness"),
        (["linear", "--mass", "100"], "is given by --mass, --stiffness (or --input NAME=VALUE), got --mass"),
        (["linear", "--mass", "100", "--stiffness", "1e5", "--height", "2"], "got --mass, --stiffness, --height"),
        (["linear", "--mass", "100", "--stiffness", "-5"], "stiffness = -5.0 N/m: must lie in (0, inf)"),
        (["column", "--height", "1.6", "--input", "axial_ratio=1.2"], "axial_ratio = 1.2: must lie in (0, 1)"),
        (["column", "--height", "1.6", "--input", "axial-ratio"], "--input 'axial-ratio' must look like NAME=VALUE"),
    ],
)
def test_mcgru_simulate_rejects_bad_arguments(argv, message, tmp_path, capsys):
    case, *rest = argv
    assert main(["simulate", case, "--record", "farfield/12a", "--pga", "0.4", *rest,
                 "--out", str(tmp_path / "x.csv")]) == 2
    assert message in capsys.readouterr().err and not (tmp_path / "x.csv").exists()


def test_mcgru_simulate_lists_valid_record_ids(tmp_path, capsys):
    assert main(["simulate", "linear", "--record", "farfield/99z", "--pga", "0.4", "--mass", "100",
                 "--stiffness", "1e5", "--out", str(tmp_path / "x.csv")]) == 2
    assert "farfield/12a" in capsys.readouterr().err


def test_column_smoke_dataset_feeds_the_datamodule(tmp_path):
    from mcgru.simulate import column

    dm = CaseDataModule("column", preset="smoke", data_dir=tmp_path, batch_size=2)
    dm.prepare_data()
    dm.setup()
    table = dm.structure_table("train")
    assert [r["name"] for r in table] == ["train/7"] and table[0]["height"] == 0.8
    mass, stiffness, frequency = column.properties(0.8, 0.3)
    assert (table[0]["mass"], table[0]["stiffness"]) == pytest.approx((mass, stiffness))
    assert table[0]["label"] == "height 0.8 m, axial_ratio 0.3"
    assert dm.fitted_scalers.structure_log.all()  # as the column declares its features
    summary = cache.load_summary(dm.dataset_path)
    row = next(s for s in summary["structures"] if s["split"] == "train")
    assert row["analyses"] == row["ok"] + row["collapsed"] + row["failed"] + row["timeout"] == 2
    assert row["peak_drift_pct"] == pytest.approx([100 * v / 0.8 for v in row["peak"]["displacement"]])
    assert row["inputs"] == {"height": 0.8, "axial_ratio": 0.3}
    assert sum(len(dm.dataset(s)) + dm.excluded(s) for s in cases.SPLITS) == 4


@pytest.mark.slow
def test_linear_paper_dataset_holds_the_papers_samples(tmp_path):
    path = build_dataset("linear", "paper", data_dir=tmp_path, progress=False)
    with h5py.File(path) as f:
        assert {s: f[s]["responses"].shape for s in cases.SPLITS} == {
            "train": (2500, 1500, 1), "val": (5120, 1500, 1), "test": (1920, 1500, 1)}
        assert f["ground_motions"].shape == (42, 1500) and f["structures"].shape == (89, 2)
        assert all(np.isfinite(f[s]["responses"][...]).all() for s in cases.SPLITS)
