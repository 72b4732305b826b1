"""What the training commands share: config arguments, the checkpoint of a file or a run id, metrics."""

from __future__ import annotations

from pathlib import Path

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


def load(args, model: str):
    """The config of a command's arguments."""
    from mcgru.config import load_config

    return load_config(args.case, model, args.preset, overrides(args), tuned=getattr(args, "tuned", False),
                       config_files=args.config_files)


def print_metrics(metrics: dict) -> None:
    for key, value in metrics.items():
        print(f"{key:18s} {value:.6g}" if isinstance(value, float) else f"{key:18s} {value}")


def checkpoint_source(source: str, tracking_uri: str | None) -> tuple[Path, str | None, object]:
    """(local checkpoint path, run id or None, store) of a checkpoint file or a run id."""
    from mcgru import tracking
    from mcgru.config import TrackingConfig

    store = tracking.Store.from_config(TrackingConfig(**({"tracking_uri": tracking_uri} if tracking_uri else {})))
    if Path(source).is_file():
        return Path(source), None, store
    if Path(source).is_dir():
        raise ValueError(f"{source} is a directory, not a checkpoint file or a run id")
    uri = store.tracking_uri
    no_store = uri.startswith("sqlite:///") and not Path(uri.removeprefix("sqlite:///")).is_file()
    if no_store or not _run_exists(store, source):
        raise ValueError(f"{source}: no such checkpoint file, and no run with that id in {uri}")
    return tracking.download(store, source, tracking.CHECKPOINT_ARTIFACT), source, store


def _run_exists(store, run_id: str) -> bool:
    from mlflow.exceptions import MlflowException

    try:
        store.client().get_run(run_id)
    except MlflowException:
        return False
    return True

