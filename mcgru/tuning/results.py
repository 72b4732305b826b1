"""What a study leaves: the best trial's parameters as a tuned config, a summary table."""

from __future__ import annotations

import collections
import datetime
import functools
from pathlib import Path

import optuna
import pandas as pd
import yaml

from mcgru.config import merge, nest
from mcgru.platform import masking
from mcgru.tuning.storage import default_storage, load_study


def write_tuned_config(study: optuna.Study, path: str | Path, storage: str, *, fidelity: str = "",
                       budget: str = "") -> Path:
    """Write the best trial's parameters as a partial training config (nested YAML), the file
    `load_config(..., tuned=True)` merges over the preset; its header says where they came from:
    the study, its preset and fidelity, its budget."""
    best = study.best_trial
    case, model, preset = (study.user_attrs.get(key) for key in ("case", "model", "preset"))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    header = (
        f"# Tuned by `mcgru tune`: study {study.study_name!r} ({masking.masked(storage)}),\n"
        f"# case {case}, model {model}, preset {preset}\n"
        + (f"# trials trained on: {fidelity}\n" if fidelity else "")
        + (f"# budget: {budget}\n" if budget else "")
        + f"# best of {len(study.trials)} trials: trial {best.number}, "
        f"{study.user_attrs.get('metric', 'value')} = {best.value:.6g}; written {when}.\n"
        f"# `mcgru train {case} --model {model} --preset {preset} --tuned` (make train PRESET={preset} TUNED=1) "
        f"applies it; at another preset: --tuned {preset} (TUNED={preset}"
        + ("; make train TUNED=1 at the paper preset, as `make tune` studies on quick" if preset == "quick" else "")
        + ").\n"
    )
    path.write_text(header + yaml.safe_dump(functools.reduce(merge, (nest(k, v) for k, v in best.params.items()), {}),
                                            sort_keys=True))
    return path


def state_counts(trials: list[optuna.trial.FrozenTrial]) -> dict[str, int]:
    return dict(collections.Counter(trial.state.name for trial in trials))


STATE_ORDER = {"COMPLETE": 0, "PRUNED": 1, "RUNNING": 2, "WAITING": 3, "FAIL": 4}


def summary_table(study_name: str, storage: str | None = None, top: int = 10) -> str:
    """The study's best `top` trials as text: completed ones by value, then pruned, running
    and failed ones; columns trial, state, the study's metric with its unit (``val/loss (-)``),
    each parameter, duration (s), error (``storage`` None: `default_storage`)."""
    storage = default_storage(storage)
    study = load_study(study_name, storage)
    trials = study.get_trials(deepcopy=False)
    sign = 1.0 if study.direction == optuna.study.StudyDirection.MINIMIZE else -1.0
    trials = sorted(
        trials,
        key=lambda t: (STATE_ORDER[t.state.name],
                       sign * t.value if t.value is not None else 0.0, t.number),
    )
    names = sorted({name for t in trials for name in t.params})
    metric = study.user_attrs.get("metric", "value")
    factor, column = 1.0, metric
    if "metric" in study.user_attrs:  # its unit as `mcgru train` prints it: val/mae in mm
        from mcgru.evaluation.metrics import metric_display
        from mcgru.units import heading

        factor, unit = metric_display(metric)
        column = heading(metric, unit)
    rows = []
    for trial in trials[:top]:
        duration = trial.duration.total_seconds() if trial.duration is not None else None
        value = trial.value * factor if trial.value is not None else float("nan")
        row = {"trial": trial.number, "state": trial.state.name, column: value}
        row.update({name.rsplit(".", 1)[-1]: trial.params.get(name) for name in names})
        row["duration_s"] = None if duration is None else round(duration, 1)
        row["error"] = trial.user_attrs.get("error", "")[:80]
        rows.append(row)
    counts = state_counts(trials)
    head = (
        f"study {study_name!r} ({masking.masked(storage)}), {metric} "
        f"({study.direction.name.lower()}): {len(trials)} trials "
        + ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    )
    if not rows:
        return head
    table = pd.DataFrame(rows).to_string(index=False, na_rep="-", float_format="{:.4g}".format)
    return f"{head}\n{table}"
