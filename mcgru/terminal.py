"""What mcgru prints on the terminal: its own results, with units and where to find them, and
none of its dependencies' chatter.

`quiet()` is called once per process, at the command line's start and by `mcgru.training.train`
(the tuner's worker processes, a user's own script): Lightning's banner ("GPU available ...")
once per process instead of once per Trainer, its litlogger advertisement never, no "Downloading
artifacts" bars nor "View run at" addresses (credentials included) from MLflow, and the one deprecation warning Lightning's own code raises on every
fit filtered. OpenSees' "Process 0 Terminating" is silenced where OpenSees is loaded
(`mcgru.simulate._column_model.import_opensees`).

`metric`, `metric_lines` write metrics as the comparison table does (metres as mm,
`mcgru.units.display`), each with its unit; `serve_ui` (`make ui`) serves
the store a run went to (`mcgru.tracking.ui_hint` names it). This module imports nothing heavy at its top: the command line's
start-up stays fast.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import warnings
from pathlib import Path

LIGHTNING_INFO_LOGGERS = ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero",
                          "lightning.pytorch.accelerators.cuda")
"""The loggers of Lightning's set-up messages (`rank_zero_info` and the CUDA accelerator's)."""
BANNER = re.compile(r"(GPU|TPU|HPU) available: |LOCAL_RANK: |You are using a CUDA device |"
                    r"Using (16bit|bfloat16) Automatic Mixed Precision")
"""What every Trainer says about the machine when it is made: shown once per process."""
ADVERT = "💡 Tip: "
"""Lightning's advertisement of its cloud logger (each Trainer without a LitLogger): never shown."""
ARTIFACT_BARS = "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR"
"""MLflow's switch of its "Downloading artifacts" bars; off unless the user sets it."""
RUN_ADDRESSES = "MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"
"""MLflow's switch of its "🏃 View run ... at: <tracking URI>/#/..." lines when a run of a tracking
server ends, which print the URI's credentials too; off (suppressed) unless the user sets it:
`mcgru.tracking.ui_hint` names the run's page, credentials masked."""
DIMENSIONLESS = "-"
"""The unit of a dimensionless metric as printed: "(-)" after a value, as "R² (-)" heads the
comparison table's column."""


class OncePerProcess(logging.Filter):
    """Lets each `BANNER` message through once in this process, the `ADVERT` never, the rest
    always (e.g. "`Trainer.fit` stopped: ..." of every fit)."""

    def __init__(self):
        super().__init__()
        self.shown: set[str] = set()

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if message.startswith(ADVERT):
            return False
        if not BANNER.match(message):
            return True
        if message in self.shown:
            return False
        self.shown.add(message)
        return True


_FILTER = OncePerProcess()


def quiet() -> None:
    """Keep the dependencies' chatter off this process's terminal (idempotent; see the module)."""
    for name in LIGHTNING_INFO_LOGGERS:  # the logger objects Lightning will use when imported
        logger = logging.getLogger(name)
        if _FILTER not in logger.filters:
            logger.addFilter(_FILTER)
    os.environ.setdefault(ARTIFACT_BARS, "false")  # read at each download; children inherit it
    os.environ.setdefault(RUN_ADDRESSES, "true")  # read when a run ends
    # Lightning 2.6's CombinedLoader flattens the dataloaders of every fit and test with its own
    # `_tree_flatten`, which constructs torch's deprecated `LeafSpec` (torch 2.13 warns); no call
    # of mcgru's avoids it: that one warning of that one module is filtered, every other stays.
    warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
                            category=FutureWarning, module=r"lightning\.pytorch\.utilities\._pytree")


def metric_display(key: str, signature=None) -> tuple[float, str]:
    """(factor from the logged SI value, unit) in which metric ``key`` is printed: MSE and MAE
    in the unit of the responses (of ``signature``'s responses, else `mcgru.metrics.UNITS`'
    metres), metres as mm as the tables show them; the others as `mcgru.metrics.UNITS` gives
    them, `DIMENSIONLESS` for "1"."""
    from mcgru.metrics import unit
    from mcgru.units import common_unit, display, squared

    name, si = key.rsplit("/", 1)[-1], unit(key)
    if name in ("mse", "mae") and signature is not None:
        parts = key.split("/")  # test/mae, or test/<response>/mae of one response
        units = [r.unit for r in signature.responses if len(parts) < 3 or r.name == parts[-2]]
        si = common_unit(units or [r.unit for r in signature.responses])
        si = squared(si) if name == "mse" else si
    factor, shown = display(si)
    return factor, DIMENSIONLESS if shown in ("1", "") else shown


def with_unit(text: str, unit: str) -> str:
    """``49.31 mm``, ``-3.936 (-)``: a printed value and its unit (`metric_display`)."""
    return f"{text} ({unit})" if unit == DIMENSIONLESS else f"{text} {unit}"


def metric(key: str, value: float, signature=None, spec: str = ".4g") -> str:
    """``test/mae 49.31 mm``: a metric's name, its value (SI, as logged) in the unit of
    `metric_display` formatted by ``spec``, and that unit."""
    factor, unit = metric_display(key, signature)
    return f"{key} {with_unit(format(value * factor, spec), unit)}"


def metric_lines(metrics: dict, signature=None) -> list[str]:
    """``test/mae   49.31 mm``: one line per metric, its name padded to the longest (18
    characters at least), 4 significant digits as in the comparison table, its unit last
    (`metric_display`); keys that are not numbers (``run_id``) with their value as it is."""
    width = max([18, *map(len, metrics)])
    lines = []
    for key, value in metrics.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            factor, unit = metric_display(key, signature)
            lines.append(f"{key:{width}s} {with_unit(f'{value * factor:>10.4g}', unit)}")
        else:
            lines.append(f"{key:{width}s} {value}")
    return lines


def serve_ui(tracking_uri: str | None = None) -> None:
    """`make ui`: print the run list's address in model-training mode and replace this process
    with ``mlflow ui`` on 127.0.0.1:5000 (the address `mcgru.tracking.ui_url` gives) over a local
    store: mcgru's default, or ``tracking_uri``.

    Raises:
        ValueError: ``tracking_uri`` is a tracking server's (it serves its own UI).
    """
    from mcgru import masking, tracking
    from mcgru.config import TrackingConfig

    config = TrackingConfig(**({"tracking_uri": tracking_uri} if tracking_uri else {}))
    if tracking.is_server(config.tracking_uri):
        raise ValueError(f"{masking.masked(config.tracking_uri)} is a tracking server: open it, it serves its own UI")
    store = tracking.Store.from_config(config)
    print("open", tracking.ui_url(store.tracking_uri, store.experiment_id(config.experiment)),
          f"(model-training mode) for {masking.masked(store.tracking_uri)}", flush=True)
    mlflow = str(Path(sys.executable).with_name("mlflow"))
    os.execv(mlflow, [mlflow, *tracking.ui_arguments(store)])
