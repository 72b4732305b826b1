"""`mcgru tune`: Optuna study of a case x model (see tuning/README.md)."""

from __future__ import annotations

import argparse
import math

from mcgru.data.cases import CASES, PRESETS
from mcgru.models import MODEL_NAMES


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "tune",
        description="Run trials of an Optuna study (created, or resumed when the --study name "
        "exists in --storage) by --workers processes on this machine until the study holds "
        "--trials trials or its --timeout is spent; writes the best parameters to "
        "<tuned-dir>/<case>-<model>-<preset>.yaml for `mcgru train --tuned`. Processes on other machines "
        "join with the same --storage (postgresql://...) and --study; --trials and --timeout "
        "count the whole study, all of them together.",
    )
    parser.add_argument("case", choices=CASES)
    parser.add_argument("--model", required=True, choices=MODEL_NAMES)
    parser.add_argument("--preset", default="paper", choices=PRESETS, help="data size and epochs (default: paper)")
    parser.add_argument(
        "--trials", type=int,
        help="the study's total number of trials, all states, over every process and machine "
        "(a study holding that many runs none; raise it to add trials)",
    )
    parser.add_argument(
        "--timeout", metavar="SECONDS",
        help="the study's wall-clock budget (s), its deadline stored in the study and shared by "
        "every process that joins before it passes; started after it passed: a new budget. No "
        "trial starts after it, none runs past it. With --trials: whichever is spent first",
    )
    parser.add_argument(
        "--min-trial-time", type=float, default=60.0, metavar="SECONDS",
        help="with --timeout: start no trial with less than this left (default 60)",
    )
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument(
        "--storage",
        help="Optuna RDB storage URL (default sqlite:///<home>/mlruns/optuna.db, the home being "
        "$MCGRU_HOME or the project root; "
        "e.g. postgresql://user:pw@host/optuna to share a study across machines)",
    )
    parser.add_argument("--study", help="study name (default <case>-<model>-<preset>)")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="config override applied to every trial, e.g. --set trainer.max_epochs=50",
    )
    parser.add_argument(
        "--search-space", help="search-space YAML (default: the shipped configs/search_space.yaml)"
    )
    parser.add_argument(
        "--tuned-dir",
        help="folder of the best-parameters YAML (default <home>/tuned)",
    )
    parser.add_argument(
        "--summary", action="store_true",
        help="print the study's best trials and exit, running nothing",
    )
    parser.add_argument("--top", type=int, default=10, help="rows of --summary (default 10)")
    parser.add_argument(
        "--heartbeat", type=int, default=60, metavar="SECONDS",
        help="running trials' heartbeat (default 60); a trial silent for 3 x this (its process "
        "killed, its machine lost) is marked FAIL",
    )
    parser.add_argument(
        "--storage-wait", type=float, default=300, metavar="SECONDS",
        help="how long a PostgreSQL --storage may be away (a restart, a network blip) before a "
        "storage call fails (default 300); running trials wait for it and go on",
    )
    parser.set_defaults(handler=run)


STOPPED_BY = {"trials": "the trial budget (--trials)", "time": "the time budget (--timeout)",
              "crash": "worker processes that died"}


def _seconds(text: str | None) -> float | None:
    """`--timeout`'s value in s; `ValueError` naming the flag unless a positive number."""
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"--timeout must be a positive number of seconds, got {text!r}")
    return value


def run(args: argparse.Namespace) -> int:
    from mcgru import tuning

    study_name = args.study or tuning.default_study_name(args.case, args.model, args.preset)
    if args.summary:
        print(tuning.summary_table(study_name, args.storage, top=args.top))
        return 0
    if args.trials is None and args.timeout is None:
        raise ValueError("give --trials N, --timeout SECONDS or both "
                         "(or --summary to print an existing study)")
    result = tuning.tune(
        args.case, args.model, n_trials=args.trials, timeout_s=_seconds(args.timeout),
        workers=args.workers, preset=args.preset, storage=args.storage, study_name=study_name,
        overrides=args.overrides, search_space=args.search_space, tuned_dir=args.tuned_dir,
        heartbeat_s=args.heartbeat, min_trial_s=args.min_trial_time, storage_wait_s=args.storage_wait,
    )
    print(tuning.summary_table(result.study_name, args.storage, top=args.top))
    states = result.states
    print(f"trials: {result.n_trials} run ({result.added_trials} during this call), "
          f"{states.get('COMPLETE', 0)} complete, {states.get('PRUNED', 0)} pruned, "
          f"{states.get('FAIL', 0)} failed; stopped by {STOPPED_BY[result.stopped_by]}"
          + (f" (deadline {result.deadline})" if result.deadline else ""))
    print(f"MLflow parent run: {result.parent_run_id}")
    if result.crashed_workers:
        print(f"worker process(es) {result.crashed_workers} died; their errors are above")
    if result.tuned_path is None:
        print("no trial completed: no tuned config written")
        return 1
    print(f"best parameters: {result.tuned_path} "
          f"(use: mcgru train {args.case} --model {args.model} --preset {args.preset} --tuned, "
          f"or at another preset --tuned {args.preset})")
    return 1 if result.crashed_workers else 0
