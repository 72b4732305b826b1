"""Per-subset tables and figures of an evaluation (matplotlib, Agg backend, files out).

A subset is one structure of the test set with all its records (the paper's 64 subsets of
cases 1-2, 5 test columns of case 3), ranked by MAE as in the paper's "MAE distribution" figures.
Scores use each sample's valid steps only (`mcgru.evaluation.Evaluation`).
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402
from torchmetrics.functional import mean_absolute_error, mean_squared_error  # noqa: E402

from mcgru.data.cache import STATUS  # noqa: E402
from mcgru.data.groundmotions import DT  # noqa: E402
from mcgru.evaluation import Evaluation  # noqa: E402
from mcgru.evaluation.intervals import suffix  # noqa: E402
from mcgru.evaluation.metrics import exceedance_scores, r2_score  # noqa: E402
from mcgru.simulate import Signature  # noqa: E402
from mcgru.units import common_unit, display  # noqa: E402


def subset_table(evaluation: Evaluation, structures: list[dict]) -> pd.DataFrame:
    """One row per test structure: its label, inputs and features, n_samples, mse (unit²), mae
    (unit), r2 (over the valid steps of every response), with several responses also
    ``<response>/mae``, ``<response>/r2`` and ``<response>/ci_mean`` of each (over its valid
    steps), ci_mean (the mean of its samples' CI, all responses together), rank_mae; where the
    case has a truncation drift also the outcomes: n_collapsed, n_truncated (drift past the
    truncation drift, collapses included) and the exceedance flagging
    (`mcgru.evaluation.exceedance_scores`: exceed_tp / fp / fn / tn, precision, recall); with
    calibrated bands their scores (`Evaluation.band_scores`: coverage_90, peak_coverage_90,
    width_90, ..., novelty_mean, the structure's out-of-range score).

    Args:
        evaluation: the `Evaluation` of the test set (`mcgru.evaluation.evaluate`), one row per sample.
        structures: `dm.structure_table("test")` rows (structure_id, name, label, inputs,
            features), one per structure.
    """
    outcomes = evaluation.truncates
    response_ci = [evaluation.response_ci(r) for r in range(len(evaluation.signature.responses))]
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
               "r2": float(r2_score(prediction, target)),
               "ci_mean": float(np.nanmean(evaluation.ci[mask]))}
        if len(evaluation.signature.responses) > 1:
            for r, name in enumerate(evaluation.signature.response_names):
                one = np.isfinite(evaluation.target[mask][..., r])
                p, t = (torch.from_numpy(a[mask][..., r][one]).double()
                        for a in (evaluation.prediction, evaluation.target))
                row |= {f"{name}/mae": float(mean_absolute_error(p, t)), f"{name}/r2": float(r2_score(p, t)),
                        f"{name}/ci_mean": float(np.nanmean(response_ci[r][mask]))}
        if outcomes:
            row["n_collapsed"] = int(np.sum(evaluation.status[mask] == STATUS.index("collapsed")))
            row["n_truncated"] = int(evaluation.exceeded[mask].sum())
            row.update({key.split("/", 1)[1]: value for key, value in exceedance_scores(
                evaluation.exceeded[mask], evaluation.predicted_exceeded[mask], "subset").items()})
        if evaluation.lower is not None:
            row.update({key.split("/", 1)[1]: value for key, value in evaluation.band_scores("subset", mask).items()})
        rows.append(row)
    table = pd.DataFrame(rows)
    table["rank_mae"] = table["mae"].rank(method="first").astype(int)
    return table.sort_values("rank_mae").reset_index(drop=True)


def response_display(signature: Signature, response: int | None = None) -> tuple[float, str]:
    """(factor, unit) in which figures show one response (or all of them): metres as mm."""
    units = [r.unit for r in signature.responses] if response is None else [signature.responses[response].unit]
    return display(common_unit(units))


def record_names(records: list[dict] | None) -> dict[int, str]:
    """record_id -> name ("farfield/12a") of `dm.record_table(split)` rows."""
    return {int(r["record_id"]): str(r["name"]) for r in records or ()}


def _record_name(names: dict[int, str], record_id) -> str:
    return names.get(int(record_id), f"record {int(record_id)}")


def plot_mae_ranking(table: pd.DataFrame, path: str | Path, *, signature: Signature,
                     title: str | None = None) -> Path:
    """Bar chart of the subsets' MAE (in the responses' unit, metres as mm) in ascending order
    (the paper's "MAE distribution"), one integer tick per rank labelled with its structure."""
    n = len(table)
    factor, unit = response_display(signature)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.26 * n + 2.0), 4.8))
    ranks = table["rank_mae"].to_numpy()
    ax.bar(ranks, table["mae"] * factor, color="tab:blue")
    ax.set_xticks(ranks)
    upright = n <= 6
    ax.set_xticklabels([f"{rank}{chr(10) if upright else ': '}"
                        f"{row['label'].replace(', ', chr(10) if upright else ', ')}"
                        for rank, (_, row) in zip(ranks, table.iterrows())],
                       rotation=0 if upright else 90, fontsize=8 if n <= 24 else 6)
    ax.set_xlim(0.4, n + 0.6)
    ax.set_xlabel(f"test subset: rank by MAE (1 = smallest): structure ({', '.join(signature.input_names)})")
    ax.set_ylabel(f"MAE ({unit})")
    ax.set_title(title or f"MAE distribution across the {n} test subsets (structures)")
    ax.grid(axis="y", lw=0.3)
    return _save(fig, path)


def representative_subsets(table: pd.DataFrame) -> dict[str, int]:
    """structure_id of the best, median and worst subset by MAE."""
    ordered = table.sort_values("rank_mae")["structure_id"].tolist()
    return {"best": ordered[0], "median": ordered[len(ordered) // 2], "worst": ordered[-1]}


def _mark_end(ax, evaluation: Evaluation, index: int) -> None:
    if evaluation.exceeded[index]:  # the simulated history ends at the truncation drift
        ax.axvline(evaluation.valid_steps[index] * DT, color="0.5", lw=0.8, ls=":",
                   label="history ends (drift limit)")


def plot_time_histories(evaluation: Evaluation, table: pd.DataFrame, path: str | Path,
                        n_records: int = 2, *, records: list[dict] | None = None) -> Path:
    """Prediction vs ground truth of the best, median and worst subsets under the same records,
    for the response the figures show (`mcgru.simulate.Signature.headline`: the drift response,
    else the first).

    The records are the `n_records` (record, PGA) pairs shared by the three subsets with the
    largest PGA, so each column of the figure shows one excitation on three structures.

    Args:
        evaluation: the `Evaluation` of the test set (`mcgru.evaluation.evaluate`), one row per sample.
        table: the `subset_table` of ``evaluation``, from which the best, median and worst subsets are taken.
        path: the image file to write (its format by its suffix, e.g. ``.png``); its folder is created.
        n_records: how many (record, PGA) pairs to show, one per column (fewer where the three subsets
            share fewer).
        records: `dm.record_table("test")` rows, for the records' names in the titles.
    """
    names = record_names(records)
    chosen = representative_subsets(table)
    keys = [set(zip(evaluation.record_id[evaluation.structure_id == s].tolist(),
                    evaluation.pga[evaluation.structure_id == s].tolist()))
            for s in chosen.values()]
    shared = sorted(set.intersection(*keys), key=lambda k: (-k[1], k[0]))[:n_records]
    fig, axes = plt.subplots(len(chosen), len(shared), figsize=(5 * len(shared), 2.4 * len(chosen)),
                             squeeze=False, sharex=True)
    time = np.arange(evaluation.target.shape[1]) * DT
    shown = evaluation.signature.headline
    factor, unit = response_display(evaluation.signature, shown)
    for row, (label, structure) in enumerate(chosen.items()):
        subset = table.set_index("structure_id").loc[structure]
        for col, (record, pga) in enumerate(shared):
            index = np.flatnonzero((evaluation.structure_id == structure)
                                   & (evaluation.record_id == record) & (evaluation.pga == pga))[0]
            ax = axes[row, col]
            ax.plot(time, evaluation.target[index, :, shown] * factor, "k-", lw=1.0, label="ground truth")
            ax.plot(time, evaluation.prediction[index, :, shown] * factor, "r--", lw=1.0, label="prediction")
            if evaluation.lower is not None:
                ax.fill_between(time, evaluation.lower[index, :, shown] * factor,
                                evaluation.upper[index, :, shown] * factor, color="tab:red", alpha=0.2, lw=0,
                                label=f"{suffix(evaluation.level)} % band")
            _mark_end(ax, evaluation, index)
            ax.set_title(f"{label} subset (rank {int(subset['rank_mae'])}): {subset['label']}; "
                         f"{_record_name(names, record)} at {pga:g} g", fontsize=8)
            ax.set_ylabel(f"{evaluation.signature.response_names[shown]} ({unit})")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7)
    return _save(fig, path)


def plot_ci_histogram(ci_by_label: dict[str, np.ndarray], path: str | Path, *,
                      colors: dict[str, str] | None = None, title: str | None = None) -> Path:
    """Distribution of the per-sample correlation index CI, one histogram per label, overlaid on
    shared bins."""
    fig, ax = plt.subplots(figsize=(7, 4))
    finite = [ci[np.isfinite(ci)] for ci in ci_by_label.values()]
    low = min([0.0, *(c.min() for c in finite if len(c))])
    bins = np.linspace(low, 1.0, 41)
    for (label, _), ci in zip(ci_by_label.items(), finite):
        color = (colors or {}).get(label)
        text = (f"{label} (mean {ci.mean():.3f}, median {np.median(ci):.3f}, n = {len(ci)})" if len(ci)
                else f"{label} (no finite CI)")
        ax.hist(ci, bins=bins, density=True, histtype="stepfilled", alpha=0.25, color=color)
        ax.hist(ci, bins=bins, density=True, histtype="step", lw=1.4, color=color, label=text)
    ax.set_xlabel("CI: Pearson correlation of prediction and ground truth per sample (1)")
    ax.set_ylabel("probability density (1)")
    ax.set_title(fitted(title or "Distribution of the correlation index CI over the test samples", fig, 9),
                 fontsize=9)
    ax.legend(fontsize=7, loc="best")  # poorly trained models have CI near 0 or below
    return _save(fig, path)


MODEL_COLORS = {"mcgru": "tab:red", "gru": "tab:blue", "lstm": "tab:green",
                "gru_static": "tab:purple", "lstm_static": "tab:olive"}
"""One colour per model in every comparison figure."""


def comparison_colors(models: dict[str, str]) -> dict[str, str]:
    """Label -> colour, for labels -> model names: the model's colour, another for a repeat."""
    spare = iter(["tab:orange", "tab:brown", "tab:pink", "tab:gray", "tab:cyan"] * 4)
    colors, used = {}, set()
    for label, model in models.items():
        color = MODEL_COLORS.get(model)
        colors[label] = color if color and color not in used else next(spare)
        used.add(colors[label])
    return colors


def _same_samples(evaluations: dict[str, Evaluation]) -> Evaluation:
    """The first evaluation, after checking that all score the same samples in the same order."""
    first = next(iter(evaluations.values()))
    for label, evaluation in evaluations.items():
        if not (np.array_equal(evaluation.structure_id, first.structure_id)
                and np.array_equal(evaluation.record_id, first.record_id)
                and np.array_equal(evaluation.pga, first.pga)):
            raise ValueError(f"{label} was scored on other samples than {next(iter(evaluations))}: "
                             "a comparison needs every model on the same test set")
    return first


def comparison_subsets(evaluations: dict[str, Evaluation], records: list[dict] | None = None) -> pd.DataFrame:
    """MAE of every model (label) on every subset of a comparison's test set, and its rank.

    A comparison scores every model on one structure's test records, so a subset is one test
    record at all its PGAs. Columns: label, record_id, record (name), n_samples, mae (m),
    rank_mae (1 = the label's smallest MAE).
    """
    names = record_names(records)
    first = _same_samples(evaluations)
    rows = []
    for label, evaluation in evaluations.items():
        for record in dict.fromkeys(first.record_id.tolist()):
            mask = evaluation.record_id == record
            error = np.abs(evaluation.prediction[mask] - evaluation.target[mask])
            rows.append({"label": label, "record_id": int(record), "record": _record_name(names, record),
                         "n_samples": int(mask.sum()), "mae": float(np.nanmean(error))})
    table = pd.DataFrame(rows)
    table["rank_mae"] = table.groupby("label")["mae"].rank(method="first").astype(int)
    return table


def plot_comparison_mae_ranking(subsets: pd.DataFrame, path: str | Path, *, colors: dict[str, str],
                                signature: Signature, legend: dict[str, str] | None = None,
                                title: str = "") -> Path:
    """The paper's MAE distribution for every model on shared axes: (a) each model's subsets in
    ascending MAE against their integer rank; (b) each subset's MAE per model, subsets ordered by
    their mean rank over the models and labelled with the record, each bar with its rank."""
    labels = list(dict.fromkeys(subsets["label"]))
    legend = legend or {label: label for label in labels}
    order = (subsets.groupby("record", sort=False)["rank_mae"].mean().sort_values(kind="stable").index.tolist())
    n = len(order)
    factor, unit = response_display(signature)
    fig, (ranked, grouped) = plt.subplots(2, 1, figsize=(max(7.0, 0.22 * n * len(labels) + 3), 8.0),
                                          sharey=True)
    for label in labels:
        mae = np.sort(subsets.loc[subsets["label"] == label, "mae"].to_numpy()) * factor
        ranked.plot(np.arange(1, n + 1), mae, "o-", ms=4, lw=1.2, color=colors[label], label=legend[label])
    ranked.set_xticks(np.arange(1, n + 1))
    ranked.set_xlim(0.5, n + 0.5)
    ranked.set_xlabel("rank of the subset by MAE, per model (1 = smallest)")
    ranked.set_ylabel(f"MAE ({unit})")
    ranked.set_title("(a) MAE distribution: each model's test subsets in ascending order", fontsize=9)
    ranked.legend(fontsize=7)
    width = 0.8 / len(labels)
    x = np.arange(n)
    for i, label in enumerate(labels):
        rows = subsets[subsets["label"] == label].set_index("record").loc[order]
        bars = grouped.bar(x + (i - (len(labels) - 1) / 2) * width, rows["mae"] * factor, width,
                           color=colors[label], label=legend[label])
        if n * len(labels) <= 60:
            grouped.bar_label(bars, labels=[str(r) for r in rows["rank_mae"]], fontsize=6, padding=1)
    grouped.set_xticks(x)
    grouped.set_xticklabels(order, rotation=30 if n > 6 else 0, ha="right" if n > 6 else "center", fontsize=8)
    grouped.set_xlabel("test subset: record at all its PGAs (bar labels: the subset's rank for that model)")
    grouped.set_ylabel(f"MAE ({unit})")
    grouped.set_title("(b) MAE per test subset and model", fontsize=9)
    for ax in (ranked, grouped):
        ax.grid(axis="y", lw=0.3)
    fig.suptitle(fitted(title, fig, 10), fontsize=10)
    return _save(fig, path)


def plot_comparison_time_histories(evaluations: dict[str, Evaluation], path: str | Path, *,
                                   colors: dict[str, str], legend: dict[str, str] | None = None,
                                   records: list[dict] | None = None, n_records: int = 4,
                                   title: str = "") -> Path:
    """Ground truth and every model's prediction under the same records: up to `n_records`
    distinct records, each at its largest PGA, one panel each, of the response the figures show
    (`mcgru.simulate.Signature.headline`)."""
    names = record_names(records)
    legend = legend or {label: label for label in evaluations}
    first = _same_samples(evaluations)
    samples = []
    for record in sorted(dict.fromkeys(first.record_id.tolist()), key=lambda r: _record_name(names, r)):
        candidates = np.flatnonzero(first.record_id == record)
        samples.append(int(candidates[np.argmax(first.pga[candidates])]))
    samples = samples[:n_records]
    fig, axes = plt.subplots(len(samples), 1, figsize=(10, 2.5 * len(samples) + 0.6), squeeze=False,
                             sharex=True)
    time = np.arange(first.target.shape[1]) * DT
    shown = first.signature.headline
    factor, unit = response_display(first.signature, shown)
    for ax, index in zip(axes[:, 0], samples):
        ax.plot(time, first.target[index, :, shown] * factor, "k-", lw=1.6, label="ground truth")
        for label, evaluation in evaluations.items():
            ax.plot(time, evaluation.prediction[index, :, shown] * factor, "-", lw=0.9, color=colors[label],
                    label=legend[label])
        _mark_end(ax, first, index)
        ax.set_title(f"{_record_name(names, first.record_id[index])} at {first.pga[index]:g} g", fontsize=8)
        ax.set_ylabel(f"{first.signature.response_names[shown]} ({unit})")
    axes[-1, 0].set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7, ncol=min(3, len(evaluations) + 1), loc="upper right")
    fig.suptitle(fitted(title, fig, 10), fontsize=10)
    return _save(fig, path)


def fitted(title: str, fig, fontsize: float) -> str:
    """``title`` with each of its lines wrapped to fit ``fig``'s width at ``fontsize`` pt (a
    character taken as 0.6 em), so that a long title, such as a fixed structure's inputs, is not
    cut at the figure's edges."""
    chars = max(20, int(fig.get_figwidth() * 72 / (0.6 * fontsize)))
    return "\n".join(textwrap.fill(line, chars) for line in title.splitlines())


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
