"""Batch prediction: `mcgru predict --batch CSV` and `--records DIR --structures CSV` write every
history (each as the single-record `mcgru predict` writes it) and a summary whose peaks,
residuals, drifts and exceedance flags follow from those histories; the checkpoint is loaded
once; every row is checked before any is predicted, and a refusal names the bad rows."""

from __future__ import annotations

import csv
from unittest import mock

import numpy as np
import pytest
import torch

from mcgru import simulate, tracking
from mcgru.cli import main
from mcgru.config import load_config
from mcgru.data.groundmotions import prepare_record, write_at2
from mcgru.prediction import Structure, summarize
from mcgru.surrogate import checkpoints
from mcgru.training import train

pytestmark = pytest.mark.usefixtures("one_thread")

TRUNCATION_DRIFT = 0.05  # configs/cases/column.yaml
RESIDUAL_STEPS = 50  # the last second at 0.02 s


@pytest.fixture(scope="module")
def column(tmp_path_factory):
    """The column's smoke training (one training column: height 0.8 m, axial ratio 0.3, 0.2 g)
    and its checkpoint file."""
    root = tmp_path_factory.mktemp("batch")
    config = load_config("column", "mcgru", "smoke", [f"tracking.tracking_uri=sqlite:///{root}/mlflow.db",
                                                      f"data.data_dir={root / 'data'}"])
    metrics = train(config)
    return tracking.Store.from_config(config).checkpoint_dir / metrics["run_id"] / "best.pt"


def read_summary(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def history(path) -> np.ndarray:
    return np.loadtxt(path, delimiter=",", skiprows=1)  # time_s, ground_acceleration_m_s2, displacement_m


def at2_records(folder, n: int):
    """n synthetic .AT2 records (m/s² at 0.01 s) in ``folder``, and their raw accelerations."""
    folder.mkdir()
    rng = np.random.default_rng(1)
    raws = [np.convolve(rng.standard_normal(3000), np.ones(5) / 5, "same") for _ in range(n)]
    return [write_at2(folder / f"r{i}.AT2", raw, 0.01, title=f"synthetic {i}") for i, raw in enumerate(raws)], raws


def test_a_batch_csv_writes_every_history_and_a_summary_of_them(column, tmp_path, capsys):
    [own], [raw] = at2_records(tmp_path / "records", 1)
    rows = tmp_path / "rows.csv"
    rows.write_text("record,pga,height,axial_ratio\n"
                    "farfield/12a,0.2,0.8,0.3\n"
                    "records/r0.AT2,0.2,0.8,0.3\n"  # relative to the CSV's folder
                    "farfield/12b, 0.2 ,0.8,0.3\n")
    out = tmp_path / "out"
    with mock.patch("mcgru.surrogate.checkpoints.load_module", wraps=checkpoints.load_module) as loads:
        assert main(["predict", str(column), "--batch", str(rows), "--out", str(out)]) == 0
    assert loads.call_count == 1  # one checkpoint load for the whole batch
    assert f"wrote 3 histories to {out / 'histories'}" in capsys.readouterr().out
    summary = read_summary(out / "summary.csv")
    assert [r["row"] for r in summary] == ["1", "2", "3"]
    assert [r["record"] for r in summary] == ["farfield/12a", str(tmp_path / "records" / "r0.AT2"), "farfield/12b"]
    mass, stiffness = simulate.get("column").features_of({"height": np.array([0.8]), "axial_ratio": np.array([0.3])},
                                                         checkpoints.load_module(column).signature.model_options)[0]
    for i, (row, record, pga) in enumerate(zip(summary, ["farfield/12a", str(own), "farfield/12b"], [0.2] * 3)):
        written = history(out / row["history"])
        single = tmp_path / f"single{i}.csv"
        assert main(["predict", str(column), "--record", record, "--pga", str(pga), "--height", "0.8",
                     "--axial-ratio", "0.3", "--out", str(single)]) == 0
        np.testing.assert_allclose(written, history(single), rtol=1e-6, atol=1e-9)  # as a single predict
        displacement = written[:, 2]
        peak, residual = np.abs(displacement).max(), abs(displacement[-RESIDUAL_STEPS:].mean())
        assert float(row["peak_displacement_m"]) == pytest.approx(peak, rel=1e-6)
        assert float(row["residual_displacement_m"]) == pytest.approx(residual, rel=1e-6)
        assert float(row["peak_drift"]) == pytest.approx(peak / 0.8, rel=1e-6)
        assert float(row["residual_drift"]) == pytest.approx(residual / 0.8, rel=1e-6)
        assert row["exceeds_truncation_drift"] == str(peak / 0.8 > TRUNCATION_DRIFT)
        assert (float(row["mass"]), float(row["stiffness"])) == pytest.approx((mass, stiffness), rel=1e-9)
        assert (float(row["pga_g"]), float(row["height"]), float(row["axial_ratio"])) == (0.2, 0.8, 0.3)
        # the band of each history (beside each response) holds it; the summary's bands hold its peaks
        lower, upper = written[:, 3], written[:, 4]  # displacement_m_lo, displacement_m_hi
        assert np.all(lower <= displacement) and np.all(displacement <= upper)
        assert float(row["peak_displacement_m_lo"]) <= peak <= float(row["peak_displacement_m_hi"])
        assert float(row["peak_drift_lo"]) <= peak / 0.8 <= float(row["peak_drift_hi"])
        probability = float(row["exceedance_probability"])
        assert 0 <= probability <= 1
        assert row["likely_exceeds_truncation_drift"] == str(float(row["peak_drift_hi"]) > TRUNCATION_DRIFT)
        assert float(row["novelty"]) >= 0
    expected = prepare_record(raw, 0.01) * 0.2  # the .AT2 file's digits aside
    np.testing.assert_allclose(history(out / summary[1]["history"])[:, 1], expected, atol=1e-6 * np.abs(expected).max())


def test_a_folder_of_records_is_crossed_with_every_structure_and_pga(column, tmp_path, capsys):
    records, raws = at2_records(tmp_path / "records", 2)
    structures = tmp_path / "structures.csv"
    structures.write_text("height,axial-ratio\n0.8,0.3\n1.6,0.38\n")
    out = tmp_path / "out"
    argv = ["predict", str(column), "--records", str(tmp_path / "records"), "--structures", str(structures),
            "--pga", "0.2", "0.3", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "row 2, row 3, row 4, row 6, row 7, row 8 lie outside the training ranges" in err
    assert "row 3: height = 1.6 m outside" in err and "row 2: pga = 0.3 g outside" in err and "row 1:" not in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()  # refused before any prediction

    assert main([*argv, "--allow-extrapolation"]) == 0
    assert "warning: extrapolating: row 3: height = 1.6 m" in capsys.readouterr().err
    summary = read_summary(out / "summary.csv")
    expected = [(str(r), pga, height) for r in records for height in (0.8, 1.6) for pga in (0.2, 0.3)]
    assert [(r["record"], float(r["pga_g"]), float(r["height"])) for r in summary] == expected
    for row in summary:
        raw = raws[[str(r) for r in records].index(row["record"])]
        ground = prepare_record(raw, 0.01) * float(row["pga_g"])
        np.testing.assert_allclose(history(out / row["history"])[:, 1], ground, atol=1e-6 * np.abs(ground).max())


def test_the_exceedance_flag_is_the_peak_drift_past_the_truncation_drift(column):
    signature = checkpoints.load_module(column).signature
    responses = np.zeros((1500, 1))
    responses[700, 0] = -0.045  # m: a drift of 0.045 / 0.8 = 5.6 %
    responses[-50:, 0] = 0.004
    by_inputs = Structure({"height": 0.8, "axial_ratio": 0.3}, {"mass": 1e5, "stiffness": 3e8})
    summary = summarize(signature, responses, by_inputs, 0.02, TRUNCATION_DRIFT)
    assert (summary.peak[0], summary.residual[0]) == pytest.approx((0.045, 0.004))
    assert (summary.peak_drift, summary.residual_drift) == pytest.approx((0.045 / 0.8, 0.004 / 0.8))
    assert summary.exceeded is True
    assert summarize(signature, responses / 2, by_inputs, 0.02, TRUNCATION_DRIFT).exceeded is False
    by_features = summarize(signature, responses, Structure(None, by_inputs.features), 0.02, TRUNCATION_DRIFT)
    assert (by_features.peak_drift, by_features.exceeded) == (None, None)  # no length: no drift


@pytest.mark.parametrize("content, argv, message", [
    ("record,pga,height\nfarfield/12a,0.2,0.8\n", [],
     "row 1: the model takes a structure by its inputs height, axial_ratio or by its features mass, stiffness, "
     "got height"),
    ("record,height,axial_ratio\nfarfield/12a,0.8,0.3\n", [], "needs the columns record, pga and the structure's"),
    ("record,pga,height,axial_ratio\nfarfield/12a,big,0.8,0.3\n", [], "row 1, column pga: 'big' is not a number"),
    ("record,pga,height,axial_ratio\nfarfield/12a,-1,0.8,0.3\n", [], "row 1: the PGA must be a finite number > 0"),
    ("record,pga,height,axial_ratio\nfarfield/99z,0.2,0.8,0.3\n", [], "is not in set farfield"),
    ("record,pga,height,axial_ratio\n", [], "no rows"),
    ("record,pga,height,axial_ratio\nfarfield/12a,0.2,0.8,0.3\n", ["--pga", "0.2"], "leave out --pga"),
    ("record,pga,height,axial_ratio\nfarfield/12a,0.2,0.8,0.3\n", ["--height", "0.8"], "leave out --height"),
    ("record,pga,height,axial_ratio\nfarfield/12a,0.2,0.8,0.3\n", ["--record", "farfield/12a"],
     "give one of --record (one record), --batch CSV, or --records DIR"),
])
def test_a_bad_batch_is_refused_in_one_line_naming_the_problem(content, argv, message, column, tmp_path, capsys):
    rows = tmp_path / "rows.csv"
    rows.write_text(content)
    assert main(["predict", str(column), "--batch", str(rows), "--out", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


# --- files a batch leaves: an earlier run's, summary.csv as a whole, no formulas -----------------


@pytest.fixture
def tiny(tmp_path):
    """An untrained tiny network of the linear case (no training: the files around it are tested),
    its training ranges wide enough for every structure here."""
    import lightning

    from mcgru.data import cases
    from mcgru.surrogate.module import SurrogateModule

    module = SurrogateModule({"name": "gru", "hidden_size": 2, "num_layers": 1}, signature=cases.signature("linear"),
                             config={"case": "linear"})
    module.train_ranges.copy_(torch.tensor([[0.0, 1e9]] * 4 + [[0.0, 10.0]], dtype=torch.float64))
    return checkpoints.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                             "pytorch-lightning_version": lightning.__version__}, tmp_path / "tiny.pt")


def crossed(tiny, tmp_path, n_records: int, out, *flags) -> list[str]:
    records = tmp_path / f"records{n_records}"
    if not records.exists():
        at2_records(records, n_records)
    structures = tmp_path / "structures.csv"
    structures.write_text("mass,stiffness\n1,100\n")
    return ["predict", str(tiny), "--records", str(records), "--structures", str(structures), "--pga", "0.3",
            "--out", str(out), *flags]


def test_out_into_the_folder_of_an_earlier_batch_is_refused_unless_overwrite(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(crossed(tiny, tmp_path, 3, out)) == 0
    (out / "notes.txt").write_text("mine")
    (out / "histories" / "plot.png").write_bytes(b"mine too")
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    with mock.patch("mcgru.surrogate.checkpoints.load_module", wraps=checkpoints.load_module) as loads:
        assert main(crossed(tiny, tmp_path, 1, out)) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(out) in err and "--overwrite" in err, err
    assert loads.call_count == 0  # refused before the checkpoint is read
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before

    assert main(crossed(tiny, tmp_path, 1, out, "--overwrite")) == 0
    assert [r["history"] for r in read_summary(out / "summary.csv")] == ["histories/1.csv"]
    assert sorted(p.name for p in (out / "histories").iterdir()) == ["1.csv", "plot.png"]  # no stale 2.csv, 3.csv
    assert (out / "notes.txt").read_text() == "mine"


def test_the_summary_is_written_whole_or_not_at_all(tiny, tmp_path, monkeypatch):
    import os

    renamed = []
    real = os.replace

    def replace(source, target, **kwargs):
        renamed.append((os.path.basename(source), os.path.basename(target)))
        real(source, target, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "out"
    assert main(crossed(tiny, tmp_path, 2, out)) == 0
    assert [target for _, target in renamed if target == "summary.csv"] == ["summary.csv"], renamed
    assert sorted(p.name for p in out.iterdir()) == ["histories", "summary.csv"]  # no temporary file left


def test_a_text_cell_that_a_spreadsheet_would_run_is_neutralised_and_numbers_are_not(tiny, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    names = ["=1+2.AT2", "+SUM(A1).AT2", "-2+3.AT2", "@cmd.AT2", "plain.AT2"]
    rng = np.random.default_rng(2)
    for name in names:
        write_at2(tmp_path / name, np.convolve(rng.standard_normal(3000), np.ones(5) / 5, "same"), 0.01)
    (tmp_path / "rows.csv").write_text("record,pga,mass,stiffness\n" + "".join(f"{n},0.3,1,100\n" for n in names))
    assert main(["predict", str(tiny), "--batch", "rows.csv", "--out", "out"]) == 0
    with open(tmp_path / "out" / "summary.csv", newline="") as f:
        header, *rows = list(csv.reader(f))
    assert [row[header.index("record")] for row in rows] == ["'=1+2.AT2", "'+SUM(A1).AT2", "'-2+3.AT2", "'@cmd.AT2",
                                                             "plain.AT2"]
    numbers = [cell for row in rows for name, cell in zip(header, row) if name not in ("record", "history")]
    assert all(float(cell) == float(cell) for cell in numbers)  # every one a number, none prefixed
