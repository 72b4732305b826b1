"""`mcgru bench`: MC-GRU vs nn.GRU training-step time, surrogate vs simulator per response -> JSON."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench",
        description=__doc__,
    )
    parser.add_argument("--out", default="bench.json", help="JSON file written (default: bench.json)")
    parser.add_argument("--quick", action="store_true",
                        help="small sizes, a few seconds (default: paper sizes B=64, T=1500)")
    parser.add_argument("--device", choices=("cpu", "cuda"), default=None,
                        help="default: cuda when available, else cpu")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from mcgru.bench import run as run_bench  # torch import only when the command runs

    run_bench(args.out, quick=args.quick, device=args.device)
    return 0
