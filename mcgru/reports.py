"""Per-subset tables and figures of an evaluation (matplotlib, Agg backend, files out).

A subset is one structure of the test set with all its records (the paper's 64 subsets of
cases 1-2, 5 test columns of case 3), ranked by MAE as in the paper's "MAE distribution" figures.
Scores use each sample's valid steps only (`mcgru.evaluation.Evaluation`).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402
from torchmetrics.functional import mean_absolute_error, mean_squared_error  # noqa: E402

from mcgru.data.cache import STATUS  # noqa: E402
from mcgru.groundmotions import DT  # noqa: E402
from mcgru.evaluation import Evaluation  # noqa: E402
from mcgru.metrics import exceedance_scores, r2_score  # noqa: E402



def subset_table(evaluation: Evaluation, structures: list[dict]) -> pd.DataFrame:
    """One row per test structure: its parameters, n_samples, mse (m²), mae (m), r2 (over the
    valid steps), rank_mae; where the case has a truncation drift also the outcomes: n_collapsed,
    n_truncated (drift past the truncation drift, collapses included) and the exceedance
    flagging (`mcgru.evaluation.exceedance_scores`: exceed_tp / fp / fn / tn, precision, recall).

    Args:
        structures: `dm.structure_table("test")` rows (structure_id, mass, stiffness,
            frequency, ...), one per structure.
    """
    outcomes = bool(np.isfinite(evaluation.truncation_displacement).any())
    rows = []
    for structure in structures:
        mask = evaluation.structure_id == structure["structure_id"]
        if not mask.any():
            continue
        valid = np.isfinite(evaluation.target[mask])
        prediction = torch.from_numpy(evaluation.prediction[mask][valid]).double()
        target = torch.from_numpy(evaluation.target[mask][valid]).double()
        row = {**structure, "n_samples": int(mask.sum()),
               "mse": float(mean_squared_error(prediction, target)),
               "mae": float(mean_absolute_error(prediction, target)),
               "r2": float(r2_score(prediction, target))}
        if outcomes:
            row["n_collapsed"] = int(np.sum(evaluation.status[mask] == STATUS.index("collapsed")))
            row["n_truncated"] = int(evaluation.exceeded[mask].sum())
            row.update({key.split("/", 1)[1]: value for key, value in exceedance_scores(
                evaluation.exceeded[mask], evaluation.predicted_exceeded[mask], "subset").items()})
        rows.append(row)
    table = pd.DataFrame(rows)
    table["rank_mae"] = table["mae"].rank(method="first").astype(int)
    return table.sort_values("rank_mae").reset_index(drop=True)


def plot_mae_ranking(table: pd.DataFrame, path: str | Path) -> Path:
    """Bar chart of the subsets' MAE in ascending order (the paper's "MAE distribution")."""
    fig, ax = plt.subplots(figsize=(max(6.0, 0.15 * len(table)), 3.5))
    ax.bar(np.arange(1, len(table) + 1), table["mae"] * 1e3, color="tab:blue")
    ax.set_xlabel("subset (rank by MAE)")
    ax.set_ylabel("MAE (mm)")
    ax.set_title("MAE distribution across test subsets")
    return _save(fig, path)


def representative_subsets(table: pd.DataFrame) -> dict[str, int]:
    """structure_id of the best, median and worst subset by MAE."""
    ordered = table.sort_values("rank_mae")["structure_id"].tolist()
    return {"best": ordered[0], "median": ordered[len(ordered) // 2], "worst": ordered[-1]}


def plot_time_histories(evaluation: Evaluation, table: pd.DataFrame, path: str | Path,
                        n_records: int = 2) -> Path:
    """Prediction vs ground truth of the best, median and worst subsets under the same records.

    The records are the `n_records` (record, PGA) pairs shared by the three subsets with the
    largest PGA, so each column of the figure shows one excitation on three structures.
    """
    chosen = representative_subsets(table)
    keys = [set(zip(evaluation.record_id[evaluation.structure_id == s].tolist(),
                    evaluation.pga[evaluation.structure_id == s].tolist()))
            for s in chosen.values()]
    shared = sorted(set.intersection(*keys), key=lambda k: (-k[1], k[0]))[:n_records]
    fig, axes = plt.subplots(len(chosen), len(shared), figsize=(5 * len(shared), 2.4 * len(chosen)),
                             squeeze=False, sharex=True)
    for row, (label, structure) in enumerate(chosen.items()):
        for col, (record, pga) in enumerate(shared):
            index = np.flatnonzero((evaluation.structure_id == structure)
                                   & (evaluation.record_id == record) & (evaluation.pga == pga))[0]
            time = np.arange(evaluation.target.shape[1]) * DT
            ax = axes[row, col]
            ax.plot(time, evaluation.target[index] * 1e3, "k-", lw=1.0, label="ground truth")
            ax.plot(time, evaluation.prediction[index] * 1e3, "r--", lw=1.0, label="prediction")
            if evaluation.exceeded[index]:  # the simulated history ends at the truncation drift
                end = evaluation.valid_steps[index] * DT
                ax.axvline(end, color="0.5", lw=0.8, ls=":", label="history ends (drift limit)")
            subset = table.set_index("structure_id").loc[structure]
            ax.set_title(f"{label} subset: m = {subset['mass']:g} kg, "
                         f"k = {subset['stiffness'] / 1e3:g} "
                         f"kN/m; record {record} at {pga:g} g", fontsize=8)
            ax.set_ylabel("displacement (mm)")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path)


def plot_ci_histogram(ci_by_label: dict[str, np.ndarray], path: str | Path) -> Path:
    """Distribution of the per-sample correlation index CI, one histogram per label."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    finite = [ci[np.isfinite(ci)] for ci in ci_by_label.values()]
    low = min([0.0, *(c.min() for c in finite if len(c))])
    bins = np.linspace(low, 1.0, 41)
    for (label, _), ci in zip(ci_by_label.items(), finite):
        ax.hist(ci, bins=bins, alpha=0.5, density=True, label=f"{label} (mean {ci.mean():.3f})")
    ax.set_xlabel("CI (Pearson correlation per sample)")
    ax.set_ylabel("density")
    ax.legend(fontsize=8)
    return _save(fig, path)


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
