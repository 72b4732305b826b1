"""`mcgru compare`: the paper's GRU/LSTM on one fixed structure against MC-GRU (Tables 6, 12)."""

from __future__ import annotations

from mcgru.cli import _common
from mcgru.data.cases import CASES
from mcgru.models import MODELS


def register(subparsers) -> None:
    compare = subparsers.add_parser(
        "compare", help="GRU/LSTM on the fixed structure vs MC-GRU (paper Tables 6, 12)",
        description="Train gru/lstm on the case's fixed structure and mcgru, gru_static, "
                    "lstm_static on the training structures; score all on the fixed structure's "
                    "test records; one parent MLflow run with a child per model.")
    compare.add_argument("case", choices=CASES)
    _common.config_arguments(compare)
    compare.add_argument("--models", nargs="+", choices=tuple(MODELS), help="default: all five")
    compare.add_argument("--fixed-structure", help="default: the case's first (baseline)")
    compare.set_defaults(handler=_compare)


def _compare(args) -> int:
    from mcgru.comparison import FIXED_STRUCTURE_MODELS, GENERALISING_MODELS, compare

    table = compare(args.case, args.preset, overrides=_common.overrides(args),
                    models=tuple(args.models or FIXED_STRUCTURE_MODELS + GENERALISING_MODELS),
                    fixed_structure=args.fixed_structure, config_files=args.config_files,
                    print_only=args.print_config)
    if table is not None:
        print(table.drop(columns="run_id").to_string(index=False, float_format="%.4g"))
    return 0
