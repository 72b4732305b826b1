"""`mcgru` command line: one sub-command module per concern, each exposing `register(subparsers)`.

A sub-command's handler receives the parsed `argparse.Namespace` and returns an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# module name under mcgru.cli -> registers one or more sub-commands
COMMAND_MODULES = ("records", "data", "column", "train", "tune", "bench")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mcgru", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"mcgru.cli.{name}")
        except ModuleNotFoundError as err:  # a concern not built yet
            if err.name != f"mcgru.cli.{name}":
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as err:
        print(f"mcgru {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
