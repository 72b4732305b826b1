"""What a study leaves: the target rung's best parameters as a tuned config, a summary table."""

from __future__ import annotations

import collections
import datetime
import functools
from pathlib import Path

import optuna
import pandas as pd
import yaml
from optuna.trial import FrozenTrial

from mcgru.config import TUNED_DEFAULT_WINS, merge, nest
from mcgru.platform import masking
from mcgru.tuning.ladder import DEFAULT_CONFIG, config_of, rung_of
from mcgru.tuning.storage import default_storage, load_study


def write_tuned_config(study: optuna.Study, best: FrozenTrial, default: FrozenTrial | None, path: str | Path,
                       storage: str, *, fidelity: str = "", budget: str = "") -> Path:
    """Write the parameters of `best` (the best trial at the target rung) as a partial training
    config (nested YAML), the file `load_config(..., tuned=True)` merges over the preset; its
    header says where they came from (the study, its preset, ladder and budget) and whether they
    beat `default` (the default's target-rung trial) there: when they do not, they are the
    default's own values and the header's first line is `TUNED_DEFAULT_WINS`."""
    case, model, preset = (study.user_attrs.get(key) for key in ("case", "model", "preset"))
    metric = study.user_attrs.get("metric", "value")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    wins = best.user_attrs["config"] == DEFAULT_CONFIG
    against = "no default at the target" if default is None else f"the default's {default.value:.6g}"
    verdict = (f"{TUNED_DEFAULT_WINS} ({metric} {best.value:.6g}): no configuration beat it; these are its values.\n"
               if wins else f"# Beats the default at the target: {metric} {best.value:.6g} against {against}.\n")
    header = (
        verdict
        + f"# Tuned by `mcgru tune`: study {study.study_name!r} ({masking.masked(storage)}),\n"
        f"# case {case}, model {model}, preset {preset}\n"
        + (f"# trials trained on: {fidelity}\n" if fidelity else "")
        + (f"# budget: {budget}\n" if budget else "")
        + f"# best of {len(study.trials)} trials at the target: trial {best.number} (configuration "
        f"{best.user_attrs['config']}), {metric} = {best.value:.6g} (validation); written {when}.\n"
        f"# `mcgru train {case} --model {model} --preset {preset} --tuned` (make train PRESET={preset} TUNED=1) "
        f"applies it; at another preset: --tuned {preset} (TUNED={preset}).\n"
    )
    path.write_text(header + yaml.safe_dump(functools.reduce(merge, (nest(k, v) for k, v in best.params.items()), {}),
                                            sort_keys=True))
    return path


def state_counts(trials: list[optuna.trial.FrozenTrial]) -> dict[str, int]:
    return dict(collections.Counter(trial.state.name for trial in trials))


STATE_ORDER = {"COMPLETE": 0, "RUNNING": 1, "WAITING": 2, "FAIL": 3}


def summary_table(study_name: str, storage: str | None = None, top: int = 10) -> str:
    """The study's best `top` trials as text: completed ones from the highest rung down, by
    value within a rung, then running, waiting and failed ones; columns trial, state, rung,
    config, the study's metric with its unit (``val/loss (-)``), each parameter, duration (s),
    error (``storage`` None: `default_storage`)."""
    storage = default_storage(storage)
    study = load_study(study_name, storage)
    trials = study.get_trials(deepcopy=False)
    sign = 1.0 if study.direction == optuna.study.StudyDirection.MINIMIZE else -1.0
    trials = sorted(
        trials,
        key=lambda t: (STATE_ORDER[t.state.name], -rung_of(t),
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
        row = {"trial": trial.number, "state": trial.state.name, "rung": rung_of(trial),
               "config": config_of(trial), column: value}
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
