"""What a dataset holds, per split and structure: `summarize` (the ``.summary.json`` sidecar) and
`format_summary` (the table `mcgru data` prints)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from mcgru.data.cache.layout import STATUS
from mcgru.data.cache.paths import sidecar, write_atomic
from mcgru.data.cases import SPLITS

RESIDUAL_WINDOW_S = 1.0
"""The residual displacement is the mean of the last second of a response, absolute."""


def frequency_hz(mass, stiffness):
    """Natural frequency sqrt(k/m) / 2 pi (Hz) of mass (kg) and stiffness (N/m)."""
    return np.sqrt(np.asarray(stiffness) / np.asarray(mass)) / (2 * np.pi)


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
    excluded (failed / timeout), and per (split, structure) the inputs, number of analyses,
    counts per `OUTCOMES`, the range of peak |displacement| (m) over the kept histories' valid
    steps and of residual displacement (m, |mean of the last `RESIDUAL_WINDOW_S`|) over the
    complete "ok" ones; with a height (column) also as drift, % of height.
    """
    with h5py.File(path, "r") as f:
        structures = f["structures"][...]
        ids = f["structure_ids"].asstr()[...]
        props = {name: d[...] for name, d in f["structure_properties"].items()}
        n_steps = int(f.attrs["n_steps"])
        window = max(1, round(RESIDUAL_WINDOW_S / float(f.attrs["dt"])))
        summary = {"file": str(path), "case": f.attrs["case"], "preset": f.attrs["preset"],
                   "variant": f.attrs["variant"], "hash": f.attrs["hash"], "splits": {}, "structures": []}
        for split in SPLITS:
            cells, status = f[split]["cells"][...], f[split]["status"][...]
            responses, valid = f[split]["responses"][...], f[split]["valid_steps"][...]
            outcome = outcomes(status, valid, n_steps)
            kept = np.isin(outcome, ("ok", "truncated", "collapsed"))
            summary["splits"][split] = {"samples": int(len(cells)), "kept": int(kept.sum()),
                                        "excluded": int((~kept).sum())}
            for s in dict.fromkeys(cells[:, 0].tolist()):
                rows = cells[:, 0] == s
                peak = np.nanmax(np.abs(responses[rows & kept]), axis=1) if (rows & kept).any() else np.zeros(0)
                complete = rows & (outcome == "ok")
                residual = np.abs(np.mean(responses[complete][:, -window:], axis=1))
                mass, stiffness = structures[s]
                entry = {"structure": str(ids[s]), "split": split, "mass_kg": float(mass),
                         "stiffness_N_per_m": float(stiffness), "frequency_Hz": float(frequency_hz(mass, stiffness)),
                         **{name: float(values[s]) for name, values in props.items()},
                         "analyses": int(rows.sum()),
                         **{name: int(np.sum(rows & (outcome == name))) for name in OUTCOMES},
                         "peak_displacement_m": _range(peak), "residual_displacement_m": _range(residual)}
                if "height" in props:
                    height = props["height"][s]
                    entry["peak_drift_pct"] = _range(100 * peak / height)
                    entry["residual_drift_pct"] = _range(100 * residual / height)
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
    """A plain-text table of `summarize`'s output (what `mcgru data` prints)."""
    def fmt_range(r, scale=1.0, digits=3):
        return "-" if r is None else f"{r[0] * scale:.{digits}g}..{r[1] * scale:.{digits}g}"

    drift = any("peak_drift_pct" in s for s in summary["structures"])
    header = (f"{'split':5} {'structure':12} {'mass kg':>9} {'k N/m':>9} {'f Hz':>6} {'n':>5} {'ok':>5} "
              f"{'trunc':>5} {'coll':>4} {'fail':>4} {'tout':>4}  ")
    header += "peak drift %       residual drift %" if drift else "peak |x| m         residual |x| m"
    lines = [header]
    for s in summary["structures"]:
        peak = s["peak_drift_pct"] if drift else s["peak_displacement_m"]
        residual = s["residual_drift_pct"] if drift else s["residual_displacement_m"]
        lines.append(
            f"{s['split']:5} {s['structure']:12} {s['mass_kg']:9.4g} {s['stiffness_N_per_m']:9.4g} "
            f"{s['frequency_Hz']:6.3g} {s['analyses']:5d} {s['ok']:5d} {s['truncated']:5d} {s['collapsed']:4d} "
            f"{s['failed']:4d} {s['timeout']:4d}  {fmt_range(peak):18} {fmt_range(residual)}"
        )
    counts = ", ".join(f"{k} {v['samples']} ({v['excluded']} excluded)" for k, v in summary["splits"].items())
    lines.append(f"samples: {counts}")
    return "\n".join(lines)
