"""A resumable checkpoint when a run is interrupted (Ctrl-C, SIGTERM)."""

from __future__ import annotations

from pathlib import Path

import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException


class InterruptCheckpoint(L.Callback):
    """Saves ``<dirpath>/<filename>.ckpt`` when fit stops on SIGINT (Ctrl-C) or SIGTERM.

    Like Lightning's `OnExceptionCheckpoint`, but other errors save nothing (a checkpoint taken
    after, e.g., a non-finite loss would replace the last good one), the file is kept at
    teardown, and its presence does not make ``fit(ckpt_path=None)`` resume from ``last``
    (which Lightning does for `OnExceptionCheckpoint`). The path saved is kept in `saved_path`.

    Args:
        dirpath: The run folder.
        filename: Checkpoint name without ``.ckpt`` (default ``last``: what ``resume=last``
            finds).
    """

    def __init__(self, dirpath: str | Path, filename: str = "last") -> None:
        self.ckpt_path = Path(dirpath) / f"{filename}.ckpt"
        self.saved_path: Path | None = None

    def on_exception(
        self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException
    ) -> None:
        """Saves the checkpoint for `KeyboardInterrupt` and Lightning's `SIGTERMException`."""
        if not isinstance(exception, KeyboardInterrupt | SIGTERMException):
            return
        if trainer.state.fn != "fit" or trainer.sanity_checking:
            return
        trainer.save_checkpoint(self.ckpt_path)
        self.saved_path = self.ckpt_path
