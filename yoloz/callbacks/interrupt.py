"""A resumable checkpoint when a run is interrupted (Ctrl-C, SIGTERM)."""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException


class InterruptCheckpoint(L.Callback):
    """Stops a fit on Ctrl-C where a resumed run continues exactly, and saves a checkpoint there.

    SIGTERM is Lightning's: the current training batch finishes (its step, its metrics, and
    validation when it is due), then the fit stops. The first Ctrl-C (SIGINT) once training has
    started does the same, by handing the process a SIGTERM: ``resume=`` then continues where
    the run would have gone on, and the resumed run equals one never interrupted (bit-identical
    on the CPU). A Ctrl-C before training starts, or a second one, stops at once; the checkpoint
    saved inside a batch makes the resumed run repeat that batch. A Ctrl-C in the last batch
    lets the fit end (`stop_requested` tells the caller). A terminal's Ctrl-C reaches the whole
    process group: loader workers ignore it (`yoloz.data.datamodule.WorkerLoader`), and a
    process forked from the fit leaves it to the fit.

    ``<dirpath>/<filename>.ckpt`` is saved on the exception. Unlike Lightning's
    `OnExceptionCheckpoint`, other errors save nothing (a checkpoint taken after, e.g., a
    non-finite loss would replace the last good one), the file is kept at teardown, and its
    presence does not make ``fit(ckpt_path=None)`` resume from ``last``. The path saved is kept
    in `saved_path`.

    Args:
        dirpath: The run folder.
        filename: Checkpoint name without ``.ckpt`` (default ``last``: what ``resume=last``
            finds).
    """

    def __init__(self, dirpath: str | Path, filename: str = "last") -> None:
        self.ckpt_path = Path(dirpath) / f"{filename}.ckpt"
        self.saved_path: Path | None = None
        #: Whether a Ctrl-C asked the fit to stop after the current batch.
        self.stop_requested = False
        self._training = False
        self._previous_handler: Any = None
        self._owner_pid = os.getpid()

    # ------------------------------------------------------------------ the Ctrl-C handler

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Installs the Ctrl-C handler for the fit (main thread, where SIGTERM exists)."""
        if stage != "fit" or threading.current_thread() is not threading.main_thread():
            return
        if os.name == "nt":  # no SIGTERM to hand on: Ctrl-C stops at once
            return
        self.stop_requested = False
        self._owner_pid = os.getpid()
        self._previous_handler = signal.signal(signal.SIGINT, self._on_sigint)

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Puts the previous Ctrl-C handler back."""
        self._training = False
        if self._previous_handler is not None:
            signal.signal(signal.SIGINT, self._previous_handler)
            self._previous_handler = None

    def _on_sigint(self, signum: int, frame: FrameType | None) -> None:
        if os.getpid() != self._owner_pid:  # a process forked from the fit: the fit decides
            return
        if self.stop_requested or not self._training:
            raise KeyboardInterrupt
        self.stop_requested = True
        print(
            "\nCtrl-C: stopping after this training batch (Ctrl-C again to stop at once)",
            file=sys.stderr,
            flush=True,
        )
        os.kill(os.getpid(), signal.SIGTERM)  # Lightning stops at the end of the batch

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """From here a first Ctrl-C waits for the end of the batch."""
        self._training = True

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Training is over: a Ctrl-C stops at once again."""
        self._training = False

    # ------------------------------------------------------------------ the checkpoint

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        """Saves the checkpoint for `KeyboardInterrupt` and Lightning's `SIGTERMException`."""
        self._training = False
        if not isinstance(exception, KeyboardInterrupt | SIGTERMException):
            return
        if trainer.state.fn != "fit" or trainer.sanity_checking:
            return
        trainer.save_checkpoint(self.ckpt_path)
        self.saved_path = self.ckpt_path
