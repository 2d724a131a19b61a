"""Auto-anchor at the start of a fit: check the anchors on the training boxes, refit if needed.

`AutoAnchor` runs `yoloz.autoanchor.check_and_fit_anchors` once, at the start of a fresh fit,
on global rank 0; the result is broadcast, every rank hands it to the module
(``pl_module.set_anchors``, ``pl_module.anchor_report``), the numeric report is logged as
``anchors/*`` and ``anchors.yaml`` is written into ``dirpath``. A resumed fit keeps the anchors
of its checkpoint (and only rewrites the file).

The callback reads its settings from the module's hyperparameters unless given explicitly:
``autoanchor`` (``module.autoanchor=...`` in the train config), ``anchor_generations``,
``anchor_init`` and ``seed``; the anchor bound ``anchor_t`` comes from ``hyp``.
`yoloz.module.YoloZModule` adds an ``AutoAnchor()`` that writes no file when the Trainer has
none, so a plain ``Trainer.fit(module)`` keeps auto-anchor; a Trainer given one (the training
command's, with the run folder) uses that one.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch

from yoloz.autoanchor import check_and_fit_anchors, check_autoanchor
from yoloz.checkpoint import ANCHORS_FILE, write_anchors_yaml
from yoloz.plain import to_plain

log = logging.getLogger(__name__)


def anchor_mode(setting: bool | str, model_cfg: Mapping[str, Any]) -> str:
    """The mode of `yoloz.autoanchor.check_and_fit_anchors` for a model config and setting.

    ``anchors: auto``, or ``default`` on a layout other than YOLOv5's (levels P3-P5 with 3
    anchors each, where the initial set is only a placeholder): ``"auto"`` (compute).
    ``default`` on YOLOv5's layout or an explicit list: ``"check"`` (recompute when BPR <
    0.98). ``autoanchor: force`` recomputes always, ``autoanchor: false`` never checks
    (``"off"``; placeholders are still replaced).

    Args:
        setting: The ``autoanchor`` setting (True, False, "check", "force" or "off").
        model_cfg: The plain model config (``anchors``, ``levels``, ``anchors_per_level``).

    Returns:
        ``"auto"``, ``"check"``, ``"force"`` or ``"off"``.
    """
    if check_autoanchor(setting) == "force":
        return "force"
    requested = model_cfg.get("anchors", "default")
    standard = (
        list(model_cfg.get("levels", [3, 4, 5])) == [3, 4, 5]
        and int(model_cfg.get("anchors_per_level", 3)) == 3
    )
    if requested == "auto" or (requested == "default" and not standard):
        return "auto"
    return "check" if setting in (True, "check") else "off"


class AutoAnchor(L.Callback):
    """Fits the anchors to the training boxes at fit start and writes ``anchors.yaml``.

    The module must offer ``model.head.anchors`` (``[L, A, 2]`` pixels), ``model.levels``,
    ``model.strides``, ``set_anchors(anchors)``, an ``anchor_report`` attribute (kept in its
    checkpoints) and hyperparameters ``model`` and ``hyp``; the data module
    ``train_box_sizes()`` (``[N, 2]`` pixels at the training size). Without the latter the fit
    is skipped.

    Args:
        dirpath: Folder of ``anchors.yaml`` (the run folder); None writes no file.
        autoanchor: True/"check", "force", False/"off" (see `anchor_mode`); None reads the
            module's ``autoanchor`` hyperparameter (default True).
        generations: Evolution generations; None reads ``anchor_generations`` (default 1000).
        seed: Seed of the fit; None reads ``seed`` (default 0).
        progress: Show the evolution's progress bar.
    """

    def __init__(
        self,
        dirpath: str | Path | None = None,
        autoanchor: bool | str | None = None,
        generations: int | None = None,
        seed: int | None = None,
        progress: bool = False,
    ) -> None:
        self.dirpath = Path(dirpath) if dirpath is not None else None
        self.autoanchor = None if autoanchor is None else check_autoanchor(autoanchor)
        self.generations = None if generations is None else int(generations)
        self.seed = None if seed is None else int(seed)
        self.progress = bool(progress)

    @property
    def path(self) -> Path | None:
        """Where ``anchors.yaml`` is written (None: nowhere)."""
        return self.dirpath / ANCHORS_FILE if self.dirpath is not None else None

    def settings(self, pl_module: L.LightningModule) -> dict[str, Any]:
        """The fit's ``mode``, ``generations``, ``seed`` and ``anchor_t`` for ``pl_module``.

        Unset arguments come from the module's hyperparameters (a `yoloz.module.YoloZModule`
        stores every ``module`` and ``hyp`` key, completed by `yoloz.schema`).
        """
        hparams = pl_module.hparams
        setting = self.autoanchor
        if setting is None:
            setting = check_autoanchor(hparams["autoanchor"])
        generations = self.generations
        if generations is None:
            generations = int(hparams["anchor_generations"])
        seed = self.seed if self.seed is not None else int(hparams["seed"])
        return {
            "mode": anchor_mode(setting, hparams["model"]),
            "init": str(hparams.get("anchor_init", "kmeans")),
            "generations": generations,
            "seed": seed,
            "anchor_t": float(hparams["hyp"]["anchor_t"]),
        }

    def fit_anchors(
        self, pl_module: L.LightningModule, wh: np.ndarray
    ) -> tuple[np.ndarray | None, dict[str, Any]]:
        """Checks the module's anchors against training boxes and recomputes them if needed.

        Args:
            pl_module: The module (its current anchors and settings).
            wh: ``[N, 2]`` training box widths and heights in pixels at the training size.

        Returns:
            ``(anchors, report)``: the new ``[L, A, 2]`` float32 anchors, or None to keep the
            current ones, and the plain report of `yoloz.autoanchor.check_and_fit_anchors`.
        """
        settings = self.settings(pl_module)
        current = pl_module.model.head.anchors.detach().cpu().numpy()
        anchors, report = check_and_fit_anchors(
            np.asarray(wh, dtype=np.float64).reshape(-1, 2),
            current,
            anchor_t=settings["anchor_t"],
            mode=settings["mode"],
            generations=settings["generations"],
            seed=settings["seed"],
            progress=self.progress,
            init=settings["init"],
        )
        report = to_plain(report)
        log.info("auto-anchor: %s", report.get("message", report))
        if not report.get("replaced", False):
            return None, report
        return np.asarray(anchors, dtype=np.float32), report

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Fits on a fresh fit (rank 0 computes, every rank receives), logs, writes the file."""
        if trainer.ckpt_path is not None:
            log.info("resuming: anchors come from the checkpoint")
        else:
            self._fit(trainer, pl_module)
            self._log_report(trainer, pl_module.anchor_report)
        if trainer.is_global_zero and self.path is not None:
            model = pl_module.model
            write_anchors_yaml(
                self.path,
                model.head.anchors,
                levels=list(model.levels),
                strides=[int(s) for s in model.strides],
                report=pl_module.anchor_report,
            )

    def _fit(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        datamodule = trainer.datamodule
        if datamodule is None or not hasattr(datamodule, "train_box_sizes"):
            return
        anchors = report = None
        if trainer.is_global_zero:
            anchors, report = self.fit_anchors(pl_module, datamodule.train_box_sizes())
        anchors = trainer.strategy.broadcast(anchors, src=0)
        if anchors is not None:
            pl_module.set_anchors(torch.as_tensor(anchors, dtype=torch.float32))
        pl_module.anchor_report = trainer.strategy.broadcast(report, src=0)

    @staticmethod
    def _log_report(trainer: L.Trainer, report: Mapping[str, Any] | None) -> None:
        if report is None:
            return
        metrics = {
            f"anchors/{k}": float(v) for k, v in report.items() if isinstance(v, int | float | bool)
        }
        for logger in trainer.loggers:
            logger.log_metrics(metrics, step=trainer.global_step)
