"""What a dataset holds, per split and structure: `summarize` (the ``.summary.json`` sidecar) and
`format_summary` (the table `mcgru data` prints), in the simulator's own names and units."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from mcgru import simulate
from mcgru.data.cache.layout import STATUS
from mcgru.data.cache.paths import sidecar, write_atomic
from mcgru.data.cases import SPLITS
from mcgru.units import with_unit

RESIDUAL_WINDOW_S = 1.0
"""The residual displacement is the mean of the last second of a response, absolute."""


def _range(values) -> list[float] | None:
    return [float(np.min(values)), float(np.max(values))] if len(values) else None


OUTCOMES = ("ok", "truncated", "collapsed", "failed", "timeout")
"""Summary counts per analysis, a partition: "ok" = ended ok within the truncation drift,
"truncated" = ended ok but passed it (kept up to there), then the other `STATUS` values."""


def outcomes(status: np.ndarray, valid: np.ndarray, n_steps: int) -> np.ndarray:
    """[n] str in `OUTCOMES` from status codes [n] and valid steps [n]."""
    names = np.asarray(STATUS, dtype=object)[status]
    names[(names == "ok") & (valid < n_steps)] = "truncated"
    return names.astype(str)


def summarize(path: Path) -> dict:
    """Summary of a dataset: per split the samples (analyses), kept (with a valid history) and
    excluded (failed / timeout), and per (split, structure) its inputs and features, the number
    of analyses, counts per `OUTCOMES`, and per response the range of peak |response| over the
    kept histories' valid steps and of residual (|mean of the last `RESIDUAL_WINDOW_S`|) over the
    complete "ok" ones (``peak``, ``residual``: {response: [min, max]} in its unit); where the
    simulator declares drifts also the largest of them, % (``peak_drift_pct``,
    ``residual_drift_pct``: the peak |drift| over the drifts and steps, the largest |residual
    drift|).
    """
    with h5py.File(path, "r") as f:
        signature = simulate.Signature.from_dict(json.loads(f.attrs["signature"]))
        features = f["structures"][...]
        ids = f["structure_ids"].asstr()[...]
        inputs = {name: f["inputs"][name][...] for name in signature.input_names}
        n_steps = int(f.attrs["n_steps"])
        window = max(1, round(RESIDUAL_WINDOW_S / float(f.attrs["dt"])))
        summary = {"file": str(path), "case": f.attrs["case"], "preset": f.attrs["preset"],
                   "variant": f.attrs["variant"], "hash": f.attrs["hash"], "signature": signature.to_dict(),
                   "splits": {}, "structures": []}
        for split in SPLITS:
            cells, status = f[split]["cells"][...], f[split]["status"][...]
            responses, valid = f[split]["responses"][...], f[split]["valid_steps"][...]  # [n, T, R]
            outcome = outcomes(status, valid, n_steps)
            kept = np.isin(outcome, ("ok", "truncated", "collapsed"))
            summary["splits"][split] = {"samples": int(len(cells)), "kept": int(kept.sum()),
                                        "excluded": int((~kept).sum())}
            for s in dict.fromkeys(cells[:, 0].tolist()):
                rows = cells[:, 0] == s
                peak = (np.nanmax(np.abs(responses[rows & kept]), axis=1) if (rows & kept).any()
                        else np.zeros((0, len(signature.responses))))  # [n_kept, R]
                complete = responses[rows & (outcome == "ok")]
                residual = np.abs(np.mean(complete[:, -window:], axis=1))
                entry = {"structure": str(ids[s]), "split": split,
                         "inputs": {name: float(values[s]) for name, values in inputs.items()},
                         "features": {name: float(features[s, i]) for i, name in enumerate(signature.feature_names)},
                         "analyses": int(rows.sum()),
                         **{name: int(np.sum(rows & (outcome == name))) for name in OUTCOMES},
                         "peak": {name: _range(peak[:, r]) for r, name in enumerate(signature.response_names)},
                         "residual": {name: _range(residual[:, r])
                                      for r, name in enumerate(signature.response_names)}}
                if signature.drifts:
                    lengths = {name: values[s] for name, values in inputs.items()}
                    drift = signature.drift_histories(responses[rows & kept], lengths)  # [n_kept, T, D]
                    peak_drift = np.nanmax(np.abs(drift), axis=(1, 2)) if len(drift) else np.zeros(0)
                    residual_drift = np.abs(np.mean(signature.drift_histories(complete, lengths)[:, -window:],
                                                    axis=1)).max(axis=1, initial=0.0)
                    entry["peak_drift_pct"] = _range(100 * peak_drift)
                    entry["residual_drift_pct"] = _range(100 * residual_drift)
                summary["structures"].append(entry)
    return summary


def load_summary(path: Path) -> dict:
    """The summary JSON next to a dataset (recomputed and rewritten if missing or unreadable)."""
    written = sidecar(Path(path), ".summary.json")
    try:
        return json.loads(written.read_text())
    except (OSError, ValueError):
        summary = summarize(Path(path))
        write_atomic(written, json.dumps(summary, indent=1))
        return summary


def format_summary(summary: dict) -> str:
    """A plain-text table of `summarize`'s output (what `mcgru data` prints): per structure its
    inputs, the outcome counts, the peak and residual of every response, and of the largest
    drift (%) where the simulator declares drifts (one drift of a response over a length, the
    column's, stands for that response)."""
    def fmt_range(r, digits=3):
        return "-" if r is None else f"{r[0]:.{digits}g}..{r[1]:.{digits}g}"

    signature = simulate.Signature.from_dict(summary["signature"])
    drifts = signature.drifts
    as_drift = drifts[0].response if len(drifts) == 1 and drifts[0].below is None else None
    columns = [with_unit(i.name, i.unit) for i in signature.inputs]
    ranges = [label for r in signature.responses if r.name != as_drift
              for label in (with_unit(f"peak {r.name}", r.unit), with_unit(f"residual {r.name}", r.unit))]
    ranges += ["peak drift %", "residual drift %"] if drifts else []
    widths = [max(9, len(c)) for c in columns]
    range_widths = [max(18, len(label)) for label in ranges]
    header = (f"{'split':5} {'structure':12} " + " ".join(f"{c:>{w}}" for c, w in zip(columns, widths))
              + f" {'n':>5} {'ok':>5} {'trunc':>5} {'coll':>4} {'fail':>4} {'tout':>4}  "
              + " ".join(f"{label:{w}}" for label, w in zip(ranges, range_widths)))
    lines = [header.rstrip()]
    for s in summary["structures"]:
        values = [s[kind][r.name] for r in signature.responses if r.name != as_drift for kind in ("peak", "residual")]
        if drifts:
            values += [s["peak_drift_pct"], s["residual_drift_pct"]]
        lines.append((
            f"{s['split']:5} {s['structure']:12} "
            + " ".join(f"{s['inputs'][i.name]:>{w}.4g}" for i, w in zip(signature.inputs, widths))
            + f" {s['analyses']:5d} {s['ok']:5d} {s['truncated']:5d} {s['collapsed']:4d} "
            f"{s['failed']:4d} {s['timeout']:4d}  "
            + " ".join(f"{fmt_range(v):{w}}" for v, w in zip(values, range_widths))).rstrip())
    counts = ", ".join(f"{k} {v['samples']} ({v['excluded']} excluded)" for k, v in summary["splits"].items())
    lines.append(f"samples: {counts}")
    return "\n".join(lines)
