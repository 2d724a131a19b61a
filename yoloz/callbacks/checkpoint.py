"""`RunCheckpoint`: Lightning's `ModelCheckpoint` without the warning a run folder always gets.

A run folder already holds Hydra's ``.hydra/`` and ``config.yaml`` when the checkpoint callbacks
start, so Lightning's "Checkpoint directory exists and is not empty" would show on every fresh
run. Here it is given only when a fresh (not resumed) run finds checkpoints in the folder.
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities import rank_zero_warn


class RunCheckpoint(ModelCheckpoint):
    """`ModelCheckpoint` (same arguments) that warns only about existing checkpoint files."""

    _folder: Path | None = None

    @property
    def state_key(self) -> str:
        """`ModelCheckpoint`'s key, so runs saved with either class resume with the other."""
        return super().state_key.replace(type(self).__qualname__, "ModelCheckpoint", 1)

    # Replaces ModelCheckpoint's private (name-mangled) check of the folder in `setup`, which
    # runs before the trainer knows whether it resumes: the check moves to `on_fit_start`.
    def _ModelCheckpoint__warn_if_dir_not_empty(self, dirpath: str | Path) -> None:  # noqa: N802
        self._folder = Path(dirpath) if self.save_top_k != 0 else None

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Warns when a fresh (not resumed) run finds checkpoints in its folder."""
        folder, self._folder = self._folder, None
        if folder is None or trainer.ckpt_path is not None or not folder.is_dir():
            return
        existing = sorted(p.name for p in folder.glob("*.ckpt"))
        if existing:
            rank_zero_warn(
                f"{folder} already holds {', '.join(existing)} from an earlier run; a fresh run "
                "overwrites them (resume=... continues that run)"
            )
