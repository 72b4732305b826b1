"""Every analysis kept, valid up to the truncation drift: exact prefixes, masked scores, outcomes.

The column tests run real OpenSees analyses (test column 1 under three test records at 0.5 g:
one stays below the truncation drift, one passes it and ends ok, one collapses).
"""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader
from torchmetrics.functional import mean_absolute_error, mean_squared_error, pearson_corrcoef

from mcgru.data import build_dataset, cache, cases
from mcgru.evaluation import Evaluation, evaluate, reports
from mcgru.evaluation.metrics import SubsetR2, masked_pearson, r2_score
from mcgru.platform import resources
from mcgru.simulate import Feature, Input, Response, Signature, column
from mcgru.surrogate import CaseDataModule
from mcgru.surrogate.module import SurrogateModule


@pytest.fixture(scope="module")
def column_case(tmp_path_factory):
    """A column dataset (smoke preset at 0.5 g, 3 test records) and its configs folder."""
    root = tmp_path_factory.mktemp("column")
    configs = root / "configs"
    shutil.copytree(resources.CONFIG_DIR, configs)
    path = configs / "cases" / "column.yaml"
    smoke = "    records: {train: 2, val: 1, test: 1}\n    pga_g: [0.2]"
    assert smoke in path.read_text()
    path.write_text(path.read_text().replace(smoke, "    records: {train: 1, val: 1, test: 3}\n    pga_g: [0.5]"))
    patch = pytest.MonkeyPatch()
    patch.setattr(resources, "CONFIG_DIR", configs)
    cases.load_case.cache_clear()
    try:
        yield build_dataset("column", "smoke", data_dir=root / "data", progress=False), root / "data"
    finally:
        patch.undo()
        cases.load_case.cache_clear()


def test_every_column_history_is_the_simulators_up_to_the_truncation_drift(column_case):
    path, _ = column_case
    with h5py.File(path) as f:
        records, pga = f["ground_motions"][...], f["pga_g"][...]
        height = f["inputs"]["height"][...]
        ratio = f["inputs"]["axial_ratio"][...]
        cells = f["test"]["cells"][...]
        stored, valid = f["test"]["responses"][..., 0], f["test"]["valid_steps"][...]  # [n, T] of the one response
        status = [cache.STATUS[code] for code in f["test"]["status"][...]]
        drift = f.attrs["truncation_drift"]
    s = cells[:, 0]
    truth = column.simulate(records[cells[:, 1]] * pga[cells[:, 2], None], 0.02, height[s], ratio[s],
                            progress=False, **cases.simulator_options("column"))
    assert sorted(status) == ["collapsed", "ok", "ok"] and status == list(truth.status)
    n_steps = stored.shape[1]
    for row in range(len(cells)):
        beyond = np.flatnonzero(np.abs(truth.displacement[row]) > drift * height[s[row]])
        expected = beyond[0] if len(beyond) else n_steps
        assert valid[row] == expected
        np.testing.assert_array_equal(stored[row, :expected], truth.displacement[row, :expected].astype(np.float32))
        assert np.isnan(stored[row, expected:]).all()
    assert sorted(valid < n_steps) == [False, True, True]  # one complete, one truncated ok, one collapse
    summary = cache.load_summary(path)
    test_column = next(row for row in summary["structures"] if row["split"] == "test")
    assert {k: test_column[k] for k in cache.OUTCOMES} == {
        "ok": 1, "truncated": 1, "collapsed": 1, "failed": 0, "timeout": 0}
    assert summary["splits"]["test"] == {"samples": 3, "kept": 3, "excluded": 0}
    assert max(test_column["peak_drift_pct"]) <= 100 * drift


def test_the_datamodule_serves_every_kept_history_with_its_mask(column_case):
    path, data_dir = column_case
    dm = CaseDataModule("column", preset="smoke", data_dir=str(data_dir), batch_size=3)
    dm.setup("test")
    batch = next(iter(dm.test_dataloader()))
    with h5py.File(path) as f:
        valid = f["test"]["valid_steps"][...]
        height = f["inputs"]["height"][...]
    assert len(dm.dataset("test")) == 3 and dm.excluded("test") == 0
    assert batch["mask"][..., 0].sum(dim=1).tolist() == valid.tolist()
    assert (batch["response"][~batch["mask"]] == 0).all()  # invalid steps hold 0, not NaN
    test_column = dm.structure_table("test")[0]["structure_id"]
    assert batch["drift_length"][:, 0].tolist() == pytest.approx([height[test_column]] * 3)
    assert batch["truncation_drift"].tolist() == pytest.approx([0.05] * 3)
    assert dm.truncation_drift == 0.05


def test_masked_scores_equal_the_scores_of_the_valid_steps_by_hand():
    """evaluate(), the subset table and the exceedance counts over the valid steps, in numpy."""
    rng = np.random.default_rng(0)
    n, steps = 6, 40
    target = np.cumsum(rng.standard_normal((n, steps)), axis=1) * 1e-3
    prediction = target + 3e-4 * rng.standard_normal((n, steps))
    valid = np.array([40, 25, 7, 40, 12, 33])
    height, limit = 1.6, 0.005  # the drift ratio: 8 mm of displacement
    mask = np.arange(steps)[None, :] < valid[:, None]
    structure = np.array([0, 0, 0, 1, 1, 1])
    batch = {"ground_motion": torch.zeros(n, steps, 1), "structure": torch.zeros(n, 2),
             "response": torch.tensor(np.where(mask, target, 0.0), dtype=torch.float32)[..., None],
             "mask": torch.tensor(mask)[..., None], "status": torch.zeros(n, dtype=torch.long),
             "structure_id": torch.tensor(structure), "record_id": torch.arange(n),
             "pga": torch.full((n,), 0.5), "drift_length": torch.full((n, 1), height),
             "truncation_drift": torch.full((n,), limit), "inputs": torch.tensor([[height, 0.3]] * n)}

    class Fixed(torch.nn.Module):
        def forward(self, ground_motion, structure):
            return torch.tensor(prediction, dtype=torch.float32)[..., None]

    module = SurrogateModule({"name": "gru", "hidden_size": 2, "num_layers": 1},  # unit scalers
                             signature=cases.signature("column"))
    module.network = Fixed()
    result = evaluate(module, DataLoader([batch], batch_size=None), accelerator="cpu")
    p, t = prediction.astype(np.float32)[mask], target.astype(np.float32)[mask]
    assert result.metrics["test/mse"] == pytest.approx(np.mean((p - t) ** 2), rel=1e-5)
    assert result.metrics["test/mae"] == pytest.approx(np.mean(np.abs(p - t)), rel=1e-5)
    assert result.metrics["test/r2"] == pytest.approx(1 - np.sum((p - t) ** 2) / np.sum((t - t.mean()) ** 2), rel=1e-5)
    ci = [np.corrcoef(prediction[i, :valid[i]], target[i, :valid[i]])[0, 1] for i in range(n)]
    np.testing.assert_allclose(result.ci, ci, rtol=1e-5)
    assert np.isnan(result.target[~mask]).all() and result.valid_steps.tolist() == valid.tolist()

    exceeded = valid < steps
    flagged = np.abs(prediction.astype(np.float32)).max(axis=1) / height > limit
    assert result.metrics["test/exceed_tp"] == np.sum(exceeded & flagged)
    assert result.metrics["test/exceed_fn"] == np.sum(exceeded & ~flagged)
    assert result.metrics["test/exceed_fp"] == np.sum(~exceeded & flagged)
    tp = np.sum(exceeded & flagged)
    assert result.metrics["test/exceed_recall"] == pytest.approx(tp / exceeded.sum())

    table = reports.subset_table(result, [{"structure_id": 0, "mass": 1.0, "stiffness": 1.0},
                                          {"structure_id": 1, "mass": 2.0, "stiffness": 2.0}])
    for row in table.itertuples():
        rows = structure == row.structure_id
        error = (prediction[rows] - target[rows]).astype(np.float32)[mask[rows]]
        assert row.mae == pytest.approx(np.abs(error).mean(), rel=1e-5)
        assert row.n_truncated == exceeded[rows].sum() and row.n_collapsed == 0
        assert row.exceed_tp + row.exceed_fn == exceeded[rows].sum()


def test_the_subset_table_scores_every_response_of_every_structure_on_its_valid_steps():
    """Two floors, two structures, histories cut at different steps: each structure's
    <floor>/mae and <floor>/r2 are numpy's over that floor's valid steps, and <floor>/ci_mean is
    the mean of np.corrcoef's per sample over its valid steps."""
    rng = np.random.default_rng(1)
    n, steps = 4, 30
    target = np.cumsum(rng.standard_normal((n, steps, 2)), axis=1) * 1e-3
    prediction = target + 2e-4 * rng.standard_normal((n, steps, 2))
    valid, structure = np.array([30, 12, 30, 21]), np.array([0, 0, 1, 1])
    target[np.arange(steps)[None, :] >= valid[:, None]] = np.nan
    two_floors = Signature("toy", inputs=(Input("h", "m"),), features=(Feature("h", "m"),),
                           responses=(Response("floor_1", "m"), Response("floor_2", "m")))
    evaluation = Evaluation(metrics={}, prediction=prediction, target=target, valid_steps=valid,
                            drift_length=np.zeros((n, 0)), truncation_drift=np.full(n, np.inf),
                            status=np.zeros(n, int), ci=np.ones(n), structure_id=structure,
                            record_id=np.arange(n), pga=np.full(n, 0.5), signature=two_floors)
    table = reports.subset_table(evaluation, [{"structure_id": 0, "name": "a"}, {"structure_id": 1, "name": "b"}])
    for row in table.to_dict("records"):
        for floor in (0, 1):
            t = target[structure == row["structure_id"]][..., floor]
            p = prediction[structure == row["structure_id"]][..., floor][np.isfinite(t)]
            t = t[np.isfinite(t)]
            assert row[f"floor_{floor + 1}/mae"] == pytest.approx(np.abs(p - t).mean(), rel=1e-12)
            assert row[f"floor_{floor + 1}/r2"] == pytest.approx(1 - np.sum((p - t) ** 2) / np.sum((t - t.mean()) ** 2),
                                                                rel=1e-12)
            ci = [np.corrcoef(prediction[i, :valid[i], floor], target[i, :valid[i], floor])[0, 1]
                  for i in np.flatnonzero(structure == row["structure_id"])]
            assert row[f"floor_{floor + 1}/ci_mean"] == pytest.approx(np.mean(ci), rel=1e-12)


def test_sdof_scores_are_those_of_every_step(tmp_path):
    """An SDOF case's mask is all True: the loss is nn.functional.mse_loss of the whole batch and
    the scores equal those of every step computed without a mask, digit for digit."""
    build_dataset("linear", "smoke", data_dir=tmp_path, progress=False)
    dm = CaseDataModule("linear", preset="smoke", data_dir=str(tmp_path), batch_size=8)
    dm.setup("test")
    torch.manual_seed(0)
    module = SurrogateModule({"name": "gru", "hidden_size": 4, "num_layers": 1}, signature=cases.signature("linear"))
    module.scalers.load_state_dict(dm.scalers)

    batch = next(iter(dm.test_dataloader()))
    assert batch["mask"].all()
    loss, prediction = module._loss(batch)
    assert torch.equal(loss, torch.nn.functional.mse_loss(prediction, batch["response"]))

    result = evaluate(module, dm.test_dataloader(), accelerator="cpu")
    prediction = torch.from_numpy(result.prediction).flatten()
    target = torch.from_numpy(result.target).flatten()
    assert result.metrics["test/mse"] == float(mean_squared_error(prediction, target))
    assert result.metrics["test/mae"] == float(mean_absolute_error(prediction, target))
    r2 = 1 - torch.sum((prediction - target) ** 2) / torch.sum((target - target.mean()) ** 2)
    assert result.metrics["test/r2"] == pytest.approx(float(r2), rel=1e-5)
    unmasked_ci = pearson_corrcoef(torch.from_numpy(result.prediction[..., 0]).T.double(),
                                   torch.from_numpy(result.target[..., 0]).T.double())
    np.testing.assert_allclose(result.ci, unmasked_ci.numpy(), rtol=1e-12)
    assert not any(key.startswith("test/exceed") for key in result.metrics)
    assert "n_truncated" not in reports.subset_table(result, dm.structure_table("test"))


def test_r2_of_millimetre_displacements_is_not_rounded_to_one():
    """torchmetrics' R2Score scores a residual sum below 1e-4 as a perfect 1.0; ours does not."""
    target = torch.linspace(-1e-3, 1e-3, 200) ** 3 * 1e6  # metres, |x| <= 1 mm
    prediction = target + 1e-4 * torch.sin(torch.arange(200.0))
    by_hand = 1 - torch.sum((prediction - target) ** 2) / torch.sum((target - target.mean()) ** 2)
    assert 0.5 < by_hand < 0.999
    assert float(r2_score(prediction, target)) == pytest.approx(float(by_hand), rel=1e-5)


def test_r2_per_subset_is_the_r2_of_each_subset_alone():
    """`SubsetR2` (val/<structure>/r2) on mm-scale data in two updates equals `r2_score` of each
    subset's values; a subset with no value is NaN."""
    generator = torch.Generator().manual_seed(0)
    target = torch.randn(300, generator=generator, dtype=torch.float64) * 1e-3
    prediction = target + torch.randn(300, generator=generator, dtype=torch.float64) * 3e-4
    subset = torch.randint(0, 3, (300,), generator=generator) * 2  # subsets 0, 2, 4 of 6
    metric = SubsetR2(6)
    metric.update(prediction[:120], target[:120], subset[:120])
    metric.update(prediction[120:], target[120:], subset[120:])
    r2 = metric.compute()
    for s in (0, 2, 4):
        assert float(r2[s]) == pytest.approx(float(r2_score(prediction[subset == s], target[subset == s])), rel=1e-12)
    assert torch.isnan(r2[[1, 3, 5]]).all()
    one = SubsetR2(1)  # one validation structure, id 0 (a fixed-structure run)
    one.update(prediction, target, torch.zeros(300, dtype=torch.long))
    assert float(one.compute()) == pytest.approx(float(r2_score(prediction, target)), rel=1e-12)


def test_masked_pearson_of_full_rows_is_pearson():
    x, y = torch.randn(3, 50, dtype=torch.float64), torch.randn(3, 50, dtype=torch.float64)
    full = torch.ones(3, 50, dtype=torch.bool)
    torch.testing.assert_close(masked_pearson(x, y, full), pearson_corrcoef(x.T, y.T), rtol=1e-12, atol=0)


def test_quick_and_paper_column_presets_keep_every_analysis_count():
    assert cases.resolve("column", "quick").sample_counts() == {"train": 300, "val": 60, "test": 150}
    assert cases.resolve("column", "paper").sample_counts() == {"train": 3000, "val": 240, "test": 150}


@pytest.mark.slow
def test_quick_column_dataset_keeps_every_analysis(tmp_path):
    """`mcgru data column --preset quick` from an empty cache: every analysis is a sample."""
    path = build_dataset("column", "quick", data_dir=tmp_path, progress=False)
    dm = CaseDataModule("column", preset="quick", data_dir=tmp_path)
    dm.setup("fit")
    assert {s: len(dm.dataset(s)) for s in cases.SPLITS} == {"train": 300, "val": 60, "test": 150}
    assert all(dm.excluded(s) == 0 for s in cases.SPLITS)
    summary = cache.load_summary(path)
    assert all(row["failed"] == row["timeout"] == 0 for row in summary["structures"])
