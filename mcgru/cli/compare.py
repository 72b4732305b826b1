"""`mcgru compare`: the paper's GRU/LSTM on one fixed structure against MC-GRU (Tables 6, 12),
trained here or taken from existing runs (``--runs``)."""

from __future__ import annotations

import sys

from mcgru.cli import _common
from mcgru.data.cases import CASES
from mcgru.models import MODEL_NAMES


def register(subparsers) -> None:
    compare = subparsers.add_parser(
        "compare",
        description="Train gru/lstm on the case's fixed structure and mcgru (and, with --models, "
                    "gru_static, lstm_static) on the training structures; score all on the fixed structure's "
                    "test records; one parent MLflow run with a child per model, holding the "
                    "table and the figures of all models. With --runs, compare existing runs "
                    "instead (their checkpoints, scored on the same records; nothing is trained).")
    compare.add_argument("case", nargs="?", choices=CASES, help="required unless --runs is given")
    _common.config_arguments(compare)
    compare.add_argument("--models", nargs="+", choices=MODEL_NAMES,
                         help="default: the paper's gru lstm mcgru (Tables 6, 12)")
    compare.add_argument("--fixed-structure", help="default: the case's first (baseline); with "
                         "--runs the one the fixed-structure runs were trained on")
    compare.add_argument("--runs", nargs="+", metavar="RUN_ID",
                         help="compare these existing runs (of one case and preset) without "
                              "training; --set tracking.tracking_uri=... names their store and "
                              "--set applies to every run's config (e.g. data.data_dir=...)")
    compare.set_defaults(handler=_compare)


def _compare(args) -> int:
    from mcgru.comparison import PAPER_MODELS, compare, compare_runs

    if args.runs:
        if args.models or args.config_files or args.print_config:
            raise ValueError("--runs takes the runs' own configs: --models, --config and "
                             "--print-config do not apply")
        table = compare_runs(args.runs, overrides=_common.overrides(args),
                             fixed_structure=args.fixed_structure, case=args.case)
    elif args.case is None:
        raise ValueError("give a CASE to train and compare, or --runs RUN_ID RUN_ID ...")
    else:
        table = compare(args.case, args.preset, overrides=_common.overrides(args),
                        models=tuple(args.models or PAPER_MODELS),
                        fixed_structure=args.fixed_structure, config_files=args.config_files,
                        print_only=args.print_config)
    if table is not None:
        from mcgru import terminal, tracking

        print(table.drop(columns="run id").to_string(index=False, float_format=lambda v: f"{v:.4g}"))
        url = tracking.ui_url(table.attrs["tracking_uri"], table.attrs["experiment_id"], table.attrs["run_id"],
                              "artifacts/compare/mae_ranking.png")
        print(f"comparison run {table.attrs['run_id']}; in the MLflow UI "
              f"({terminal.ui_hint(table.attrs['tracking_uri'])}): {url}", file=sys.stderr)
    return 0
