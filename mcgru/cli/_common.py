"""What the training commands share: config arguments, the checkpoint of a file or a run id, metrics."""

from __future__ import annotations

import argparse

from mcgru.data.cases import PRESETS


def config_arguments(parser) -> None:
    """--preset, --config, --set, --print-config and one flag per Trainer option of the schema."""
    from mcgru.config import cli_trainer_flags

    parser.add_argument("--preset", default="paper", choices=PRESETS)
    parser.add_argument("--config", dest="config_files", action="append", default=[], metavar="FILE",
                        help="your own partial YAML config, layered over the preset (repeatable)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="KEY=VALUE", help="config override, e.g. optim.lr=3e-4 (repeatable)")
    parser.add_argument("--print-config", action="store_true",
                        help="print the merged, validated config and exit, running nothing")
    for key in cli_trainer_flags():
        parser.add_argument(f"--{key.replace('_', '-')}", dest=f"trainer_{key}", metavar="VALUE",
                            help=f"= --set trainer.{key}=VALUE")


def overrides(args) -> list[str]:
    """--set overrides, then the Trainer flags given."""
    from mcgru.config import cli_trainer_flags

    flags = [f"trainer.{key}={value}" for key in cli_trainer_flags()
             if (value := getattr(args, f"trainer_{key}")) is not None]
    return [*args.overrides, *flags]


def config_of(args, model: str):
    """The config of a command's arguments."""
    from mcgru.config import load_config

    return load_config(args.case, model, args.preset, overrides(args), tuned=getattr(args, "tuned", False),
                       config_files=args.config_files)


def tracking_arguments(parser) -> None:
    """--tracking-uri and --set tracking.KEY=VALUE: the store of a run id (evaluate, predict)."""
    parser.add_argument("--tracking-uri", help="store of a RUN_ID, e.g. http://host:5000 "
                        "(= --set tracking.tracking_uri=...; default: $MLFLOW_TRACKING_URI, else the "
                        "home's sqlite store, <MCGRU_HOME or project root>/mlruns/mlflow.db)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="tracking override, e.g. tracking.tracking_uri=http://host:5000 (repeatable)")


def tracking_uri(args) -> str | None:
    """The tracking URI of `tracking_arguments` (None: the default store); other keys refused."""
    from mcgru.config import parse_override

    uri = None
    for text in args.overrides:
        parsed = parse_override(text)
        if list(parsed) != ["tracking"] or list(parsed["tracking"]) != ["tracking_uri"]:
            raise ValueError(f"--set {text}: this command takes tracking.tracking_uri only (the model's "
                             "own config comes with its checkpoint)")
        uri = str(parsed["tracking"]["tracking_uri"])
    return args.tracking_uri or uri


INPUT_FLAG = "input"
"""``--input NAME=VALUE``: any structure input or feature by name (repeatable)."""


def _flag(name: str) -> str:
    return f"--{name.replace('_', '-')}"


def known_quantities(kinds: tuple[str, ...]) -> dict[str, tuple[str, list[str]]]:
    """{name: (unit, simulators)} of the ``kinds`` ("inputs", "features") of every case's
    simulator (a simulator that cannot be loaded is left out: using it says why)."""
    from mcgru import simulate
    from mcgru.data import cases

    quantities: dict[str, tuple[str, list[str]]] = {}
    for case in cases.CASES:
        try:
            simulator = simulate.get(cases.simulator_name(case))
        except ValueError:
            continue
        for item in (item for kind in kinds for item in getattr(simulator, kind)):
            users = quantities.setdefault(item.name, (item.unit, []))[1]
            if simulator.name not in users:
                users.append(simulator.name)
    return quantities


def structure_arguments(parser, kinds: tuple[str, ...]) -> None:
    """``--<name> VALUE`` for each input (and feature) of the known simulators, and
    ``--input NAME=VALUE`` for any (a name whose flag the command already has, too)."""
    for name, (unit, users) in known_quantities(kinds).items():
        if _flag(name) not in parser._option_string_actions:
            parser.add_argument(_flag(name), dest=f"structure_{name}", type=float, metavar="VALUE",
                                help=f"{unit} ({', '.join(users)})")
    parser.add_argument(f"--{INPUT_FLAG}", dest="structure_values", action="append", default=[],
                        metavar="NAME=VALUE", help="a structure input by name, e.g. --input height=1.6 (repeatable)")


def structure_values(args) -> dict[str, float]:
    """{name: value} of the flags of `structure_arguments` that were given."""
    values = {key.removeprefix("structure_"): value for key, value in vars(args).items()
              if key.startswith("structure_") and key != "structure_values" and value is not None}
    for text in args.structure_values:
        name, sep, value = text.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name:
            raise ValueError(f"--{INPUT_FLAG} {text!r} must look like NAME=VALUE, e.g. height=1.6")
        if name in values:
            raise ValueError(f"{name} is given twice")
        try:
            values[name] = float(value)
        except ValueError:
            raise ValueError(f"--{INPUT_FLAG} {text!r}: {value!r} is not a number") from None
    return values


def flags(names) -> str:
    """``--height --axial-ratio``: the flags of some names."""
    return ", ".join(map(_flag, names)) or "(none)"


def band_level(text: str) -> float:
    """--level: a calibrated band's nominal level, a float in (0, 1); argparse's one-line error otherwise."""
    from mcgru.evaluation.intervals import check_level

    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"level = {text!r} is not a number; valid: a level in (0, 1), "
                                         "e.g. 0.9") from None
    try:
        return check_level(value)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
