"""What a fragility study leaves: ``fragility.csv`` (per structure and damage state θ and β of the
surrogate, of its band and of the simulator, their differences, the agreement and the costs),
``stripes.csv`` (the counts they were fitted to), ``fragility.png`` (the curves), or, at one
stripe, ``scenario.csv`` (each structure's probability of passing each damage state); the lines
printed; and the MLflow run in experiment `EXPERIMENT`, tagged with the model's run id.
"""

from __future__ import annotations

import csv
import datetime
import io
import math
import textwrap
from pathlib import Path

import numpy as np

from mcgru.fragility import fit
from mcgru.fragility.analysis import Result

EXPERIMENT = "fragility"
FRAGILITY_FILE, STRIPES_FILE, FIGURE_FILE = "fragility.csv", "stripes.csv", "fragility.png"
SCENARIO_FILE = "scenario.csv"
OUTPUTS = (FRAGILITY_FILE, STRIPES_FILE, FIGURE_FILE, SCENARIO_FILE)
MODEL_RUN_TAG = "mcgru.model_run_id"
"""The tag of a fragility run naming the training run whose model it used."""
MAX_PANELS = 12
"""The figure shows the curves of the first this many structures."""


def _cell(value):
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def _write(path: Path, header: list[str], rows: list[list]) -> None:
    from mcgru.data.cache.paths import write_atomic

    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(header)
    writer.writerows([[_cell(v) for v in row] for row in rows])
    write_atomic(path, text.getvalue())


def _relative(a: float, b: float) -> float:
    return a / b - 1 if b and math.isfinite(a) and math.isfinite(b) else math.nan


def fragility_rows(result: Result) -> tuple[list[str], list[list]]:
    """The header and rows of ``fragility.csv``: one per structure and damage state."""
    point, low, high = (result.curves(d) for d in (result.surrogate.drift, result.surrogate.lower,
                                                   result.surrogate.upper))
    simulator, agreement = result.curves(None if result.simulator is None else result.simulator.drift), \
        result.agreement()
    header = ["structure", "in_range", "state", "drift", "theta_surrogate", "beta_surrogate"]
    header += ["theta_band_upper_drift", "beta_band_upper_drift", "theta_band_lower_drift", "beta_band_lower_drift"]
    header += ["seconds_surrogate"]
    if simulator is not None:
        header += ["theta_simulator", "beta_simulator", "theta_error", "beta_error", "agreement", "seconds_simulator"]
    header += ["note"]
    rows = []
    for s, target in enumerate(result.targets):
        for k, state in enumerate(result.states):
            curve = point[s][k]
            row = [target.name, result.in_range[s], state.name, state.drift, curve.theta, curve.beta]
            bands = (high[s][k], low[s][k]) if high is not None else ()  # of the upper, of the lower drifts
            row += [v for c in bands for v in (c.theta, c.beta)] if bands else [math.nan] * 4
            row += [result.surrogate.seconds]
            notes = [f"surrogate: {curve.note}"] if curve.note else []
            if simulator is not None:
                other = simulator[s][k]
                row += [other.theta, other.beta, _relative(curve.theta, other.theta), curve.beta - other.beta,
                        float(agreement[s]), result.simulator.seconds]
                notes += [f"simulator: {other.note}"] if other.note else []
            rows.append([*row, "; ".join(notes)])
    return header, rows


def stripe_rows(result: Result) -> tuple[list[str], list[list]]:
    """The header and rows of ``stripes.csv``: per structure, damage state and stripe the
    analyses and how many passed the state, on each side, and the mean calibrated probability."""
    from mcgru.fragility import study

    n, passed = study.counts(result.surrogate.drift, result.thresholds)
    header = ["structure", "state", "pga_g", "analyses_surrogate", "passed_surrogate", "probability_calibrated"]
    if result.simulator is not None:
        n_sim, passed_sim = study.counts(result.simulator.drift, result.thresholds)
        header += ["analyses_simulator", "passed_simulator"]
    rows = []
    for s, target in enumerate(result.targets):
        for k, state in enumerate(result.states):
            for m, pga in enumerate(result.stripes):
                row = [target.name, state.name, pga, int(n[s, m]), int(passed[s, k, m]),
                       math.nan if result.calibrated is None else float(result.calibrated[s, k, m])]
                if result.simulator is not None:
                    row += [int(n_sim[s, m]), int(passed_sim[s, k, m])]
                rows.append(row)
    return header, rows


def scenario_rows(result: Result) -> tuple[list[str], list[list]]:
    """At one stripe, the header and rows of ``scenario.csv``: per structure (its inputs, whether
    it is in the training ranges) the probability over the records of passing each damage state
    (the surrogate's share, its calibrated probability, the simulator's share with the check),
    and of ending in each state (none, then each; the surrogate's shares)."""
    from mcgru.fragility import study

    names = list(result.targets[0].given)
    n, passed = study.counts(result.surrogate.drift, result.thresholds)
    share = passed[..., 0] / np.maximum(n, 1)[..., :1]  # [S, K]
    header = ["structure", *names, "in_range", "pga_g", "records"]
    header += [f"p_{state.name}" for state in result.states]
    header += [f"p_{state.name}_calibrated" for state in result.states]
    if result.simulator is not None:
        n_sim, passed_sim = study.counts(result.simulator.drift, result.thresholds)
        header += [f"p_{state.name}_simulator" for state in result.states]
    header += ["p_in_none", *[f"p_in_{state.name}" for state in result.states]]
    rows = []
    for s, target in enumerate(result.targets):
        row = [target.name, *(target.given[k] for k in names), result.in_range[s], result.stripes[0], int(n[s, 0]),
               *map(float, share[s])]
        row += ([math.nan] * len(result.states) if result.calibrated is None
                else [float(p) for p in result.calibrated[s, :, 0]])
        if result.simulator is not None:
            row += [float(p) / max(int(n_sim[s, 0]), 1) for p in passed_sim[s, :, 0]]
        cumulative = [1.0, *map(float, share[s]), 0.0]
        rows.append([*row, *(cumulative[i] - cumulative[i + 1] for i in range(len(result.states) + 1))])
    return header, rows


def plot(result: Result, path: Path) -> Path:
    """The curves of the first `MAX_PANELS` structures, one panel each: per damage state the
    surrogate's (solid) with its band (shaded between the curves of its lower and upper peak
    drifts), the simulator's (dashed) and the shares of its analyses that passed (points)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mcgru.fragility import study

    shown = result.targets[:MAX_PANELS]
    columns = min(3, len(shown))
    rows = -(-len(shown) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.3 * rows), squeeze=False)
    x = np.linspace(0, 1.15 * max(result.stripes), 200)[1:]
    point, low, high = (result.curves(d) for d in (result.surrogate.drift, result.surrogate.lower,
                                                   result.surrogate.upper))
    simulated = None if result.simulator is None else result.curves(result.simulator.drift)
    if simulated is not None:
        n_sim, passed_sim = study.counts(result.simulator.drift, result.thresholds)
    colors = plt.get_cmap("viridis")(np.linspace(0, 0.9, len(result.states)))
    for s, (target, ax) in enumerate(zip(shown, axes.ravel())):
        for k, (state, color) in enumerate(zip(result.states, colors)):
            ax.plot(x, point[s][k].probability(x), color=color, label=f"{state.name} (> {100 * state.drift:g} %)")
            if low is not None:
                pair = np.stack([low[s][k].probability(x), high[s][k].probability(x)])
                if np.isfinite(pair).all():
                    ax.fill_between(x, pair.min(0), pair.max(0), color=color, alpha=0.2, lw=0)
            if simulated is not None:
                ax.plot(x, simulated[s][k].probability(x), color=color, ls="--")
                ax.plot(result.stripes, passed_sim[s, k] / np.maximum(n_sim[s], 1), "o", color=color, ms=4)
        beyond = "" if result.in_range[s] else " (beyond the training ranges)"
        ax.set(title=f"{target.name}{beyond}", xlabel="PGA (g)", ylabel="P(passing the state)", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(shown):]:
        ax.set_visible(False)
    band = "" if result.level is None else f"; shaded: the {round(100 * result.level):g} % band's peak drifts"
    check = "" if simulated is None else "; dashed and points: the simulator"
    axes[0, 0].legend(fontsize=7, loc="lower right")
    fig.suptitle(textwrap.fill(f"solid: surrogate{band}{check}", 60 * columns), fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(result: Result, out: Path) -> list[Path]:
    """The outputs of ``result`` in folder ``out`` (those of an earlier study there, `OUTPUTS`,
    removed first; nothing else is touched): at one stripe the scenario, else the curves, the
    stripes' counts and the figure."""
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUTS:  # an earlier study's (of the other kind too): none may sit beside these
        (out / name).unlink(missing_ok=True)
    if len(result.stripes) == 1:
        _write(out / SCENARIO_FILE, *scenario_rows(result))
        return [out / SCENARIO_FILE]
    _write(out / FRAGILITY_FILE, *fragility_rows(result))
    _write(out / STRIPES_FILE, *stripe_rows(result))
    return [out / FRAGILITY_FILE, out / STRIPES_FILE, plot(result, out / FIGURE_FILE)]


def summary(result: Result) -> dict[str, float]:
    """The run's metrics: costs, speed-up, the agreement and the largest |θ| and |β| errors
    of the structures inside the training ranges (and of those beyond, apart), over the states
    whose curves the stripes determine on both sides (`fit.UNDETERMINED`: counted apart)."""
    metrics = {"seconds_surrogate": result.surrogate.seconds, "seconds_loading": result.seconds_loading,
               "analyses": float(result.surrogate.drift.size),
               "structures_per_second": len(result.targets) / max(result.surrogate.seconds, 1e-9)}
    if result.simulator is None or len(result.stripes) < 2:
        return metrics
    metrics |= {"seconds_simulator": result.simulator.seconds,
                "speedup": result.simulator.seconds / max(result.surrogate.seconds, 1e-9)}
    header, rows = fragility_rows(result)
    agreement = result.agreement()
    for inside, label in ((True, "in_range"), (False, "beyond_range")):
        chosen = [dict(zip(header, row)) for row in rows if row[1] is inside]
        held = [row for row in chosen if fit.UNDETERMINED not in row["note"]]  # both sides determined
        theta = [abs(row["theta_error"]) for row in held if math.isfinite(row["theta_error"])]
        beta = [abs(row["beta_error"]) for row in held if math.isfinite(row["beta_error"])]
        metrics[f"{label}/undetermined_states"] = float(len(chosen) - len(held))
        share = [a for a, i in zip(agreement, result.in_range) if i is inside and math.isfinite(a)]
        metrics |= {f"{label}/max_theta_error": max(theta)} if theta else {}
        metrics |= {f"{label}/max_beta_error": max(beta)} if beta else {}
        metrics |= {f"{label}/agreement": float(np.mean(share))} if share else {}
    return metrics


def _shown(value: float, spec: str) -> str:
    return "-" if not math.isfinite(value) else format(value, spec)


def lines(result: Result) -> list[str]:
    """What `mcgru fragility` prints: one line per structure and state (θ, β of both sides),
    the structures beyond the training ranges apart, then the costs."""
    out = []
    if len(result.stripes) >= 2:
        header, rows = fragility_rows(result)
        for inside in (True, False):
            chosen = [dict(zip(header, row)) for row in rows if row[1] is inside]
            if chosen:
                out.append("inside the training ranges:" if inside else "beyond the training ranges (apart):")
            for row in chosen:
                text = (f"  {row['structure']} {row['state']} (> {100 * row['drift']:g} %): surrogate θ "
                        f"{_shown(row['theta_surrogate'], '.4g')} g β {_shown(row['beta_surrogate'], '.3g')}")
                if "theta_simulator" in row:
                    text += (f" | simulator θ {_shown(row['theta_simulator'], '.4g')} g β "
                             f"{_shown(row['beta_simulator'], '.3g')} | θ error "
                             f"{_shown(100 * row['theta_error'], '+.1f')} % β error "
                             f"{_shown(row['beta_error'], '+.3f')} | same state "
                             f"{_shown(100 * row['agreement'], '.1f')} %")
                out.append(text + (f" ({row['note']})" if row["note"] else ""))
    metrics = summary(result)
    cost = (f"surrogate {metrics['seconds_surrogate']:.2f} s for {int(metrics['analyses'])} analyses "
            f"(loading included: {metrics['seconds_loading']:.2f} s), "
            f"{metrics['structures_per_second']:.3g} structures/s")
    if "speedup" in metrics:
        cost += f"; simulator {metrics['seconds_simulator']:.1f} s: {metrics['speedup']:.1f}x"
    failed = {k: v for k, v in result.statuses.items() if k in ("failed", "timeout")}
    if failed:
        cost += f"; left out: {', '.join(f'{v} {k}' for k, v in failed.items())} simulator analyses"
    return [*out, cost]


def log_run(result: Result, outputs: list[Path], tracking_uri: str | None) -> str:
    """An MLflow run in experiment `EXPERIMENT` of the store (the model run's, by default):
    params (stripes, records, states, level), the `summary` metrics, the outputs as artifacts,
    tagged with the model's run id (`MODEL_RUN_TAG`, when it came from a run); returns its id."""
    import time as clock

    import mlflow.entities

    from mcgru import tracking
    from mcgru.tracking import descriptions

    store = tracking.Store.of(tracking_uri)
    client = store.client()
    time = datetime.datetime.now(datetime.timezone.utc).strftime("%Y%m%d-%H%M%S")
    tags = {"mlflow.runName": f"{result.case}-fragility-{time}", "case": result.case, "model": "fragility",
            "model_source": result.source, "git_commit": tracking.git_commit(),
            descriptions.RUN_TYPE_TAG: "fragility"}
    if result.model_run_id:
        tags[MODEL_RUN_TAG] = result.model_run_id
    run_id = client.create_run(store.experiment_id(EXPERIMENT), tags=tags).info.run_id
    try:
        params = {"stripes_g": " ".join(f"{s:g}" for s in result.stripes), "records": len(result.records.ids),
                  "structures": len(result.targets), "check": result.simulator is not None,
                  "level": result.level, "states": " ".join(f"{s.name}={s.drift:g}" for s in result.states)}
        now = int(clock.time() * 1000)
        client.log_batch(run_id, params=[mlflow.entities.Param(k, str(v)) for k, v in params.items()],
                         metrics=[mlflow.entities.Metric(k, float(v), now, 0) for k, v in summary(result).items()])
        for path in outputs:
            client.log_artifact(run_id, str(path))
    except BaseException:
        client.set_terminated(run_id, "FAILED")
        raise
    client.set_terminated(run_id, "FINISHED")
    return run_id
