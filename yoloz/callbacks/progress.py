"""The training progress bar: ``Epoch k/N`` (from 1) instead of Lightning's ``Epoch k``."""

from __future__ import annotations

import lightning as L
from lightning.pytorch.callbacks import TQDMProgressBar


class EpochProgressBar(TQDMProgressBar):
    """Lightning's TQDM bar whose training description reads ``Epoch k/N``.

    Takes `TQDMProgressBar`'s arguments (``refresh_rate``, ``leave``).
    """

    def on_train_epoch_start(self, trainer: L.Trainer, *_: object) -> None:
        """Resets the bar and names the epoch out of ``max_epochs``."""
        super().on_train_epoch_start(trainer)
        total = trainer.max_epochs
        text = f"Epoch {trainer.current_epoch + 1}"
        if total is not None and total > 0:
            text += f"/{total}"
        self.train_progress_bar.set_description(text)
