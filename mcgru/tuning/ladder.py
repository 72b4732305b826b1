"""Successive halving over the study's trials: which configurations a rung promotes, the winner
at the target rung, and how well each rung's ranking transfers to the target's.

Each trial is one training of one configuration at one rung (`mcgru.tuning.objective`): user
attributes ``rung`` (0 = lowest) and ``config`` (the number of the configuration's rung-0 trial;
0 is the default, the config's own values). Rungs are synchronous: rung r + 1 is enqueued once
every configuration of rung r has ended, with the best ``configs[r + 1] - 1`` of them by the
study's metric (validation only) besides the default, which every rung holds from the start.
"""

from __future__ import annotations

import math

import optuna
from optuna.trial import FrozenTrial, TrialState
from scipy import stats

PROMOTED_ATTR = "promoted"  # study user attr: rung (text) -> the configs enqueued there
DEFAULT_CONFIG = 0  # the config number of the default: the study's trial 0
UNFINISHED = (TrialState.RUNNING, TrialState.WAITING)


def rung_of(trial: FrozenTrial) -> int:
    """The rung of ``trial`` (a trial the sampler made that has no attributes yet: rung 0)."""
    return trial.user_attrs.get("rung", 0)


def config_of(trial: FrozenTrial) -> int:
    """The configuration of ``trial`` (a trial without attributes yet: its own number)."""
    return trial.user_attrs.get("config", trial.number)


def at_rung(trials: list[FrozenTrial], rung: int, states=(TrialState.COMPLETE,)) -> dict[int, FrozenTrial]:
    """Config -> its trial at `rung` among `trials` in `states` (`rung_of`, `config_of`)."""
    return {config_of(t): t for t in trials if rung_of(t) == rung and t.state in states}


def _filled(study: optuna.Study, trials: list[FrozenTrial], configs: tuple[int, ...], rung: int) -> bool:
    """Whether `rung` holds every configuration it will get: rung 0 its count, a higher rung
    its promotion."""
    if rung == 0:
        return len(at_rung(trials, 0, states=tuple(TrialState))) >= configs[0]
    return str(rung) in study.user_attrs.get(PROMOTED_ATTR, {})


def finished(study: optuna.Study, configs: tuple[int, ...]) -> bool:
    """Whether the ladder has ended: its target rung filled and no trial left to run."""
    trials = study.get_trials(deepcopy=False)
    return _filled(study, trials, configs, len(configs) - 1) and not any(t.state in UNFINISHED for t in trials)


def _sign(study: optuna.Study) -> float:
    return 1.0 if study.direction == optuna.study.StudyDirection.MINIMIZE else -1.0


def promotion(study: optuna.Study, trials: list[FrozenTrial], configs: tuple[int, ...]) -> tuple[int, list[int]] | None:
    """The next rung to fill and its configurations besides the default (the best of the rung
    below by value), once that rung below has every configuration it will get and none of them
    runs; None when no rung can be filled now."""
    for rung in range(1, len(configs)):
        if _filled(study, trials, configs, rung):
            continue
        below = at_rung(trials, rung - 1, states=tuple(TrialState))
        if not _filled(study, trials, configs, rung - 1) or any(t.state in UNFINISHED for t in below.values()):
            return None
        done = [t for c, t in at_rung(trials, rung - 1).items() if c != DEFAULT_CONFIG]
        done.sort(key=lambda t: (_sign(study) * t.value, t.number))
        return rung, [t.user_attrs["config"] for t in done[:configs[rung] - 1]]
    return None


def promote(study: optuna.Study, configs: tuple[int, ...]) -> bool:
    """Enqueue the next rung's configurations (`promotion`), once: call under the study's
    "trials" lock. Whether it enqueued a rung."""
    trials = study.get_trials(deepcopy=False)
    found = promotion(study, trials, configs)
    if found is None:
        return False
    rung, chosen = found
    first = at_rung(trials, 0, states=tuple(TrialState))
    for config in chosen:
        study.enqueue_trial(dict(first[config].params), user_attrs={"rung": rung, "config": config},
                            skip_if_exists=False)
    study.set_user_attr(PROMOTED_ATTR, {**study.user_attrs.get(PROMOTED_ATTR, {}), str(rung): chosen})
    return True


def target_trials(study: optuna.Study, n_rungs: int) -> dict[int, FrozenTrial]:
    """Config -> its completed trial at the target (last) rung."""
    return at_rung(study.get_trials(deepcopy=False), n_rungs - 1)


def best_trial(study: optuna.Study, n_rungs: int) -> FrozenTrial | None:
    """The best completed trial at the target rung (the default's when it wins a tie); None
    when none completed there."""
    target = target_trials(study, n_rungs)
    if not target:
        return None
    return min(target.values(), key=lambda t: (_sign(study) * t.value, t.user_attrs["config"]))


def rank_transfer(study: optuna.Study, n_rungs: int) -> dict[int, float]:
    """Rung -> Spearman's rho between that rung's values and the target rung's, over the
    configurations completed at both (rungs below the target with at least 2 of them that
    give a finite rho)."""
    trials = study.get_trials(deepcopy=False)
    target = at_rung(trials, n_rungs - 1)
    transfer = {}
    for rung in range(n_rungs - 1):
        lower = at_rung(trials, rung)
        common = sorted(set(lower) & set(target))
        if len(common) < 2:
            continue
        rho = stats.spearmanr([lower[c].value for c in common], [target[c].value for c in common]).statistic
        if math.isfinite(rho):
            transfer[rung] = float(rho)
    return transfer
