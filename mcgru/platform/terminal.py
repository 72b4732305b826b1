"""What mcgru's processes print: none of its dependencies' chatter.

`quiet()` is called once per process, at the command line's start and by `mcgru.training.train`
(the tuner's worker processes, a user's own script): Lightning's banner ("GPU available ...")
once per process instead of once per Trainer, its litlogger advertisement never, no
"Downloading artifacts" bars nor "View run at" addresses (credentials included) from MLflow,
and the one deprecation warning Lightning's own code raises on every fit filtered. OpenSees'
"Process 0 Terminating" is silenced where OpenSees is loaded (`mcgru.simulate`). How a metric is
printed with its unit is `mcgru.evaluation.metrics.metric_lines`; the UI is `mcgru.tracking.ui`.
This module imports nothing heavy: the command line's start-up stays fast.
"""
from __future__ import annotations

import logging
import os
import re
import warnings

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
