"""Lightning's warnings and information lines that a yoloz run expects by design, silenced.

The commands silence them for the whole process (`quiet_expected_warnings`, also in each sweep
worker's task); the Python API for the duration of its call (`expected_output_quieted`), so a
user's own warning filters and loggers are as they were afterwards. Importing the package
changes no filter.
"""

from __future__ import annotations

import contextlib
import logging
import re
import sys
import warnings
from collections.abc import Iterator

#: Lightning warnings that ask nothing of a yoloz user (regular expressions of their messages).
EXPECTED_WARNINGS = (
    # The EMA model stays in eval mode inside the training module, on purpose.
    r"Found \d+ module\(s\) in eval mode",
    # Manual optimisation (gradient accumulation that ramps during warm-up) with checkpointing.
    r"Using ModelCheckpoint with manual optimization",
    # The size-binned mAP is already gathered across ranks: no second sync of the logged value.
    r"It is recommended to use `self\.log\('(val|test)/",
    # Small datasets: the per-epoch results do not depend on the step logging interval.
    r"The number of training batches \(\d+\) is smaller than the logging interval",
    # The loader workers are the config's `workers` (machine-sized in the quickstart).
    r"The '\w+' does not have many workers",
    # Lightning's use of a PyTorch helper that PyTorch deprecated.
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",
)

#: Lightning's information lines that every Trainer prints and nobody acts on: the accelerators
#: present (the run's first lines name the device used), advertisements, and the note that
#: yoloz's own model summary replaces Lightning's.
EXPECTED_INFO = re.compile(
    r"(GPU|TPU) available: |.*Tip: |Trainer already configured with model summary callbacks"
)
#: The loggers of Lightning's rank-zero messages (Lightning points its helper at one of them).
LIGHTNING_INFO_LOGGERS = (
    "lightning.pytorch.utilities.rank_zero",
    "lightning.fabric.utilities.rank_zero",
    "lightning_utilities.core.rank_zero",
)


class _DropExpectedInfo(logging.Filter):
    """Drops `EXPECTED_INFO` records."""

    def filter(self, record: logging.LogRecord) -> bool:
        return EXPECTED_INFO.match(record.getMessage()) is None


def quiet_expected_warnings() -> None:
    """Silences the Lightning warnings and information lines a yoloz run expects by design.

    `EXPECTED_WARNINGS` become warning filters and `EXPECTED_INFO` a filter of Lightning's
    rank-zero loggers. A command's ``main`` calls it, and so does each task function, which is
    what a sweep's worker processes (joblib, submitit) run; calling it again changes nothing.
    Importing the package changes no filter.
    """
    for message in EXPECTED_WARNINGS:
        warnings.filterwarnings("ignore", message=message)
    for name in LIGHTNING_INFO_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, _DropExpectedInfo) for f in logger.filters):
            logger.addFilter(_DropExpectedInfo())
    one_line_per_lightning_message()


def one_line_per_lightning_message() -> None:
    """Removes the ``lightning`` package's own console handler where the root logger prints.

    Imported after Hydra's job logging is set up (a sweep's job process), Lightning's messages
    reach both that handler ("INFO: ...") and the root logger's, so each would print twice; the
    root logger's line (the job's log format) is kept.
    """
    lightning = sys.modules.get("lightning")
    if lightning is None or not logging.getLogger().handlers:
        return  # called again once Lightning is imported (its import adds the handler)
    if not logging.getLogger("lightning.pytorch").propagate:
        return
    console = getattr(lightning, "_console", None)
    package = logging.getLogger("lightning")
    if console is not None and console in package.handlers:
        package.removeHandler(console)


@contextlib.contextmanager
def expected_output_quieted() -> Iterator[None]:
    """`quiet_expected_warnings` inside the block only (warning filters and logger filters)."""
    with warnings.catch_warnings():
        for message in EXPECTED_WARNINGS:
            warnings.filterwarnings("ignore", message=message)
        added = []
        for name in LIGHTNING_INFO_LOGGERS:
            logger = logging.getLogger(name)
            if not any(isinstance(f, _DropExpectedInfo) for f in logger.filters):
                dropper = _DropExpectedInfo()
                logger.addFilter(dropper)
                added.append((logger, dropper))
        try:
            yield
        finally:
            for logger, dropper in added:
                logger.removeFilter(dropper)
