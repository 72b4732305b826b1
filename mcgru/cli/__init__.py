"""`mcgru` command line: one sub-command module per concern, each exposing `register(subparsers)`.

A sub-command's handler receives the parsed `argparse.Namespace` and returns an exit code:
0 done, 1 failed (e.g. a non-finite loss before any checkpoint), 2 refused (bad input, one line),
130 / 143 stopped by SIGINT (Ctrl-C) / SIGTERM (a training's run is marked KILLED first).
Only the module of the command being run is imported, so `mcgru data` on a cached dataset does
not pay for importing torch or Lightning.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mcgru import terminal

# sub-command -> module under mcgru.cli that registers it
COMMANDS = {
    "records": "records",
    "data": "data",
    "simulate": "data",
    "column": "column",
    "train": "train",
    "evaluate": "evaluate",
    "predict": "predict",
    "compare": "compare",
    "tune": "tune",
    "bench": "bench",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with every sub-command, or only the one module that registers `command`."""
    parser = argparse.ArgumentParser(prog="mcgru", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    modules = [COMMANDS[command]] if command in COMMANDS else dict.fromkeys(COMMANDS.values())
    for name in modules:
        importlib.import_module(f"mcgru.cli.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    terminal.quiet()  # the dependencies' banners, bars and warnings (mcgru.terminal)
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as err:
        print(f"mcgru {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:  # Ctrl-C, or a training's `Interrupted` (SIGINT, SIGTERM)
        print(f"mcgru {args.command}: {err or 'interrupted'}", file=sys.stderr)
        return getattr(err, "exit_code", 130)


if __name__ == "__main__":
    sys.exit(main())
