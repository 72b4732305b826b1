"""`mcgru` command line: one sub-command module per concern, each exposing `register(subparsers)`.

A sub-command's handler receives the parsed `argparse.Namespace` and returns an exit code:
0 done, 1 failed (e.g. a non-finite loss before any checkpoint; a file that cannot be written, a
full disk, a server away: one line naming the path or the address; a training whose results are
not all logged: `mcgru sync`), 2 refused (bad input, one line),
130 / 143 stopped by SIGINT (Ctrl-C) / SIGTERM (a training's run is marked KILLED first).
Errors and tracebacks are printed with credentials masked (`mcgru.platform.masking`).
Only the module of the command being run is imported, so `mcgru data` on a cached dataset does
not pay for importing torch or Lightning, and `mcgru --help` (one line per command, from
`COMMANDS`) imports none of them.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

import mcgru
from mcgru.platform import masking, terminal

# sub-command -> (module under mcgru.cli that registers it, its line in `mcgru --help`)
COMMANDS = {
    "records": ("records", "list the FEMA P695 records, their metadata and split"),
    "data": ("data", "build (or find) the cached dataset of a case and print its summary"),
    "simulate": ("data", "simulate one structure under one record and write its responses as CSV"),
    "column": ("column", "RC column (case 3): properties table, cyclic pushover"),
    "train": ("train", "train a model and log one MLflow run"),
    "evaluate": ("evaluate", "re-evaluate a trained model on a test set"),
    "sync": ("sync", "log what a training could not log to its MLflow store (a server away, a full disk)"),
    "predict": ("predict", "predict the responses of a structure under your own .AT2 record"),
    "fragility": ("fragility", "fragility curves from a trained run, checked with --check against the simulator"),
    "compare": ("compare", "GRU/LSTM on the fixed structure vs MC-GRU (paper Tables 6, 12)"),
    "tune": ("tune", "Optuna study of network size and training settings (MLflow parent + child runs)"),
    "bench": ("bench", "speed benchmarks: MC-GRU vs nn.GRU training step, surrogate vs simulators"),
    "server": ("server", "the shared MLflow tracking server; authenticated beyond this machine"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of `command` in full (only the module that registers it is imported), or, for
    anything else, one line per command and no command's flags (`mcgru --help`, a typo)."""
    parser = argparse.ArgumentParser(prog="mcgru", description=mcgru.__doc__.splitlines()[0],
                                     epilog="`mcgru COMMAND --help` lists a command's arguments.")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    if command in COMMANDS:
        importlib.import_module(f"mcgru.cli.{COMMANDS[command][0]}").register(subparsers)
    else:
        for name, (_, line) in COMMANDS.items():
            subparsers.add_parser(name, help=line)
    return parser


def _masked_traceback(kind, value, trace) -> None:
    """`sys.excepthook` of the command line: the traceback, credentials masked (an MLflow
    error names the URL it called, a password in it too)."""
    print(masking.masked("".join(traceback.format_exception(kind, value, trace))), end="", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    terminal.quiet()  # the dependencies' banners, bars and warnings (mcgru.platform.terminal)
    sys.excepthook = _masked_traceback
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as err:
        print(masking.masked(f"mcgru {args.command}: error: {err}"), file=sys.stderr)
        return 2
    except OSError as err:  # mcgru's own say which file or server (WriteError, StoreUnavailable)
        print(masking.masked(f"mcgru {args.command}: error: {err}"), file=sys.stderr)
        return 1
    except KeyboardInterrupt as err:  # Ctrl-C, or a training's `Interrupted` (SIGINT, SIGTERM)
        print(masking.masked(f"mcgru {args.command}: {err or 'interrupted'}"), file=sys.stderr)
        return getattr(err, "exit_code", 130)


if __name__ == "__main__":
    sys.exit(main())
