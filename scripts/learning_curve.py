"""Learning curves of training runs from their MLflow metrics: val R² (pooled and per validation
structure) against epoch and against wall time, as a markdown table and a figure.

    python scripts/learning_curve.py RUN_ID [RUN_ID ...] --tracking-uri sqlite:///mlruns/mlflow.db \
        --labels "1 process x 2 threads" "DDP 2 x 1" --every 4 --out docs/figures/column-curve.png

Wall time is counted from each run's first logged epoch back by one epoch (the mean epoch time),
so the data build and set-up before the fit are left out. The table has a row every `--every`
epochs and the last epoch.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from mlflow.tracking import MlflowClient  # noqa: E402

from mcgru.platform import home  # noqa: E402

PER_STRUCTURE = re.compile(r"^val/(\d+)/r2$")


def curves(client: MlflowClient, run_id: str) -> dict:
    """{"epoch": [...], "minutes": [...], "val/r2": [...], "val/<i>/r2": [...]} of one run."""
    run = client.get_run(run_id)
    keys = ["val/r2", *sorted((k for k in run.data.metrics if PER_STRUCTURE.match(k)),
                              key=lambda k: int(PER_STRUCTURE.match(k).group(1)))]
    history = {key: sorted(client.get_metric_history(run_id, key), key=lambda m: m.step) for key in keys}
    epochs = {m.step: m.value for m in client.get_metric_history(run_id, "epoch")}
    pooled = history["val/r2"]
    times = [m.timestamp / 1000 for m in pooled]
    per_epoch = (times[-1] - times[0]) / max(len(times) - 1, 1)
    start = times[0] - per_epoch
    return {"name": run.info.run_name,
            "epoch": [int(epochs.get(m.step, m.step)) + 1 for m in pooled],
            "minutes": [(t - start) / 60 for t in times],
            **{key: [m.value for m in values] for key, values in history.items()}}


def table(curve: dict, every: int) -> str:
    """Markdown: epoch, minutes, pooled val R², per validation structure."""
    keys = [k for k in curve if k.startswith("val/")]
    head = ["epoch", "min", *keys]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    rows = [i for i, e in enumerate(curve["epoch"]) if e % every == 0 or e == 1]
    if len(curve["epoch"]) - 1 not in rows:
        rows.append(len(curve["epoch"]) - 1)
    for i in rows:
        values = [str(curve["epoch"][i]), f"{curve['minutes'][i]:.1f}", *(f"{curve[k][i]:.3f}" for k in keys)]
        lines.append("| " + " | ".join(values) + " |")
    return "\n".join(lines)


def figure(runs: list[tuple[str, dict]], out: Path) -> None:
    """val R² against epoch (left) and wall time (right); pooled solid, per structure thin."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for (label, curve), colour in zip(runs, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        for ax, x in zip(axes, ("epoch", "minutes")):
            ax.plot(curve[x], curve["val/r2"], color=colour, lw=2, label=f"{label}: pooled")
            for key in (k for k in curve if PER_STRUCTURE.match(k)):
                ax.plot(curve[x], curve[key], color=colour, lw=0.8, alpha=0.6,
                        ls=("--", ":", "-.")[int(PER_STRUCTURE.match(key).group(1)) % 3],
                        label=f"{label}: val column {PER_STRUCTURE.match(key).group(1)}")
    axes[0].set_xlabel("epoch (-)")
    axes[1].set_xlabel("wall time of the fit (min)")
    axes[0].set_ylabel("validation R² (-)")
    for ax in axes:
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="RUN_ID")
    parser.add_argument("--tracking-uri", default=home.tracking_uri(),
                        help="default: $MLFLOW_TRACKING_URI, else the home's store (mcgru.platform.home)")
    parser.add_argument("--labels", nargs="+", help="one per run (default: the run names)")
    parser.add_argument("--every", type=int, default=5, help="table row every N epochs")
    parser.add_argument("--out", type=Path, help="figure (PNG) to write")
    args = parser.parse_args()
    client = MlflowClient(args.tracking_uri)
    runs = [(label, curves(client, run_id)) for label, run_id in
            zip(args.labels or [None] * len(args.runs), args.runs)]
    runs = [(label or curve["name"], curve) for label, curve in runs]
    for (label, curve), run_id in zip(runs, args.runs):
        print(f"\n{label} (run {run_id[:8]}, {curve['name']})\n\n{table(curve, args.every)}")
    if args.out:
        figure(runs, args.out)
        print(f"\nwritten {args.out}")


if __name__ == "__main__":
    main()
