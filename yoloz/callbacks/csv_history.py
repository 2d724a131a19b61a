"""A metrics CSV that survives resume: `CSVLogger` and its `CSVHistory` callback.

Lightning's `~lightning.pytorch.loggers.CSVLogger` deletes an existing ``metrics.csv`` when a
new run writes into the same folder (and warns "Previous log files in this directory will be
deleted"), so a resumed run loses the rows of the epochs before the interruption. Here the
logger keeps the file, and `CSVHistory` stores in every checkpoint the logging step it was taken
at: a run resumed from that checkpoint first drops the rows of later steps (the resumed run logs
them again), so each row is in the file once. A fresh run in a folder that already has a
``metrics.csv`` starts a new one.
"""

from __future__ import annotations

import csv
import os
from typing import Any

import lightning as L
from lightning.pytorch.loggers import CSVLogger as LightningCSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter


class _KeepingWriter(ExperimentWriter):
    """An `ExperimentWriter` that appends to an existing metrics file instead of deleting it."""

    def __init__(self, log_dir: str) -> None:
        super().__init__(log_dir=log_dir)
        if os.path.isfile(self.metrics_file_path):
            with open(self.metrics_file_path, newline="") as handle:
                self.metrics_keys = list(next(csv.reader(handle), []))

    def _check_log_dir_exists(self) -> None:
        """Keeps what is there (Lightning's writer warns and deletes the metrics file)."""

    def keep_through_step(self, step: int | None) -> None:
        """Drops the rows of the metrics file logged at a step after ``step`` (None: all rows).

        Args:
            step: The last logging step to keep (a checkpoint's ``_batches_that_stepped``).
        """
        self.save()
        if not os.path.isfile(self.metrics_file_path):
            return
        if step is None:
            os.remove(self.metrics_file_path)
            self.metrics_keys = []
            return
        with open(self.metrics_file_path, newline="") as handle:
            reader = csv.DictReader(handle)
            header = list(reader.fieldnames or [])
            rows = [row for row in reader if _step(row) <= step]
        with open(self.metrics_file_path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=header)
            writer.writeheader()
            writer.writerows(rows)
        self.metrics_keys = header


def _step(row: dict[str, str]) -> float:
    try:
        return float(row.get("step") or "nan")
    except ValueError:
        return float("nan")


class CSVLogger(LightningCSVLogger):
    """Lightning's CSVLogger whose ``metrics.csv`` is kept across resumes (module docstring).

    Takes the same arguments. The training task adds a `CSVHistory` callback for it.
    """

    @property
    def experiment(self) -> _KeepingWriter:
        """The writer (created on first use, appending to an existing file)."""
        if self._experiment is not None:
            return self._experiment
        self._fs.makedirs(self.root_dir, exist_ok=True)
        self._experiment = _KeepingWriter(log_dir=self.log_dir)
        return self._experiment


class CSVHistory(L.Callback):
    """Records in each checkpoint the last logging step; on resume, drops the rows after it.

    Lightning logs the rows of a batch at the batch's step (``_batches_that_stepped``, also what
    it saves in the checkpoint) and a resumed run continues at the next step, so the rows kept
    are those of the steps the checkpoint covers. Acts on every `CSVLogger` of the trainer
    (global rank 0 writes the file).
    """

    def __init__(self) -> None:
        self._trainer: L.Trainer | None = None
        self._resume_step: int | None = None
        self._restored = False

    def _loggers(self, trainer: L.Trainer | None) -> list[CSVLogger]:
        if trainer is None or not trainer.is_global_zero:
            return []
        return [lg for lg in trainer.loggers if isinstance(lg, CSVLogger)]

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Remembers the trainer (``state_dict`` is called without it)."""
        self._trainer = trainer

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Cuts the file back to the checkpoint's steps on resume; starts a new one otherwise.

        A checkpoint without this callback's state (an older run) keeps the whole file.
        """
        resumed = trainer.ckpt_path is not None
        if resumed and not self._restored:
            return
        for logger in self._loggers(trainer):
            logger.experiment.keep_through_step(self._resume_step if resumed else None)

    def state_dict(self) -> dict[str, Any]:
        """Flushes the logger; returns ``{"last_step": the loop's logging step}``."""
        for logger in self._loggers(self._trainer):
            logger.save()
        step = 0
        if self._trainer is not None:
            step = int(self._trainer.fit_loop.epoch_loop._batches_that_stepped)
        return {"last_step": step}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Keeps the logging step of the checkpoint being resumed."""
        self._resume_step = int(state_dict.get("last_step", 0))
        self._restored = True
