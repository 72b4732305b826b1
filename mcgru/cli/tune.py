"""`mcgru tune`: Optuna study of a case x model (see tuning/README.md)."""

from __future__ import annotations

import argparse
import math

from mcgru.data.cases import CASES, PRESETS
from mcgru.models import MODEL_NAMES


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "tune",
        description="Run a successive-halving Optuna study (created, or resumed when the --study name "
        "exists in --storage) whose last rung is --preset's own schedule: many configurations on "
        "few epochs, the best promoted to more, the finalists trained to the target, the default "
        "among them; by --workers processes on this machine until the ladder ends or its --timeout "
        "is spent. Writes the target's best parameters (or the default's, when it wins) to "
        "<tuned-dir>/<case>-<model>-<preset>.yaml for `mcgru train --tuned`. Processes on other machines "
        "join with the same --storage (postgresql://...) and --study; the ladder and --timeout "
        "count the whole study, all of them together.",
    )
    parser.add_argument("case", choices=CASES)
    parser.add_argument("--model", required=True, choices=MODEL_NAMES)
    parser.add_argument("--preset", default="paper", choices=PRESETS,
                        help="the target: data size and schedule of the last rung (default: paper)")
    parser.add_argument(
        "--rungs", nargs="+", metavar="RUNG",
        help="the rung ladder, e.g. --rungs 8x5 4x15 3: CONFIGURATIONSxEPOCHS per rung, the last "
        "(the target's schedule) CONFIGURATIONS only, the default among each rung's (default: the "
        "search space's ladder for the case)",
    )
    parser.add_argument(
        "--timeout", metavar="SECONDS",
        help="the study's wall-clock budget (s), its deadline stored in the study and shared by "
        "every process that joins before it passes; started after it passed: a new budget. No "
        "training starts after it; one that started runs its rung to the end (default: none, the "
        "ladder bounds the study)",
    )
    parser.add_argument(
        "--min-trial-time", type=float, default=60.0, metavar="SECONDS",
        help="with --timeout: start no trial with less than this left (default 60)",
    )
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--devices", type=int,
                        help="processes each training runs on (DDP, ddp_spawn; default: the cores shared "
                        "out over the workers)")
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


STOPPED_BY = {"ladder": "the end of its rung ladder", "time": "the time budget (--timeout)",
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
    result = tuning.tune(
        args.case, args.model, rungs=args.rungs, timeout_s=_seconds(args.timeout),
        workers=args.workers, devices=args.devices, preset=args.preset, storage=args.storage, study_name=study_name,
        overrides=args.overrides, search_space=args.search_space, tuned_dir=args.tuned_dir,
        heartbeat_s=args.heartbeat, min_trial_s=args.min_trial_time, storage_wait_s=args.storage_wait,
    )
    print(tuning.summary_table(result.study_name, args.storage, top=args.top))
    states = result.states
    print(f"trainings: {result.n_trials} run ({result.added_trials} during this call), "
          f"{states.get('COMPLETE', 0)} complete, {states.get('FAIL', 0)} failed; stopped by "
          f"{STOPPED_BY[result.stopped_by]}" + (f" (deadline {result.deadline})" if result.deadline else ""))
    if result.rank_transfer:
        print("rank transfer to the target (Spearman's rho): "
              + ", ".join(f"rung {rung} {rho:+.2f}" for rung, rho in result.rank_transfer.items()))
    print(f"MLflow parent run: {result.parent_run_id}")
    if result.crashed_workers:
        print(f"worker process(es) {result.crashed_workers} died; their errors are above")
    if result.tuned_path is None:
        print("no trial completed at the target rung: no tuned config written")
        return 1
    default = "none" if result.default_value is None else f"{result.default_value:.6g}"
    print(f"at the target ({args.preset}): best {result.best_value:.6g}, default {default}; "
          + ("the default wins, the tuned file keeps it" if result.default_wins else "the best beats the default"))
    print(f"best parameters: {result.tuned_path} "
          f"(use: mcgru train {args.case} --model {args.model} --preset {args.preset} --tuned, "
          f"or at another preset --tuned {args.preset})")
    return 1 if result.crashed_workers else 0
