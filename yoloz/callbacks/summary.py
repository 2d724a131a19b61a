"""The model summary of a fit: Lightning's table, headed by the model's name, with its GFLOPs.

Lightning counts FLOPs only when the module sets ``example_input_array``, which adds a forward
pass to every summary and logger; this summary instead runs
`yoloz.models.summary.count_gflops` once, on the detector at the training image size.
"""

from __future__ import annotations

import logging
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import ModelSummary
from lightning.pytorch.utilities.rank_zero import rank_zero_info

from yoloz.models.summary import count_gflops
from yoloz.ops import DEFAULT_IMG_SIZE

log = logging.getLogger(__name__)


def summary_title(pl_module: L.LightningModule) -> tuple[str, float]:
    """The summary's first line and the GFLOPs (NaN when they cannot be counted).

    Reads ``hparams.model.name`` and ``hparams.img_size`` (`yoloz.module.YoloZModule`) and
    counts the GFLOPs of ``pl_module.model`` (the module itself when it has none).
    """
    hparams = getattr(pl_module, "hparams", {})
    model_cfg = hparams.get("model") or {}
    name = model_cfg.get("name") if hasattr(model_cfg, "get") else None
    name = name or type(pl_module).__name__
    img_size = int(hparams.get("img_size") or DEFAULT_IMG_SIZE)
    model = getattr(pl_module, "model", pl_module)
    try:
        gflops = float(count_gflops(model, img_size))
    except Exception as exc:  # noqa: BLE001 - a summary never stops a fit
        log.info("model summary: GFLOPs not counted (%s)", exc)
        gflops = float("nan")
    shown = "?" if gflops != gflops else f"{gflops:.3g}"
    return f"Model {name}: {shown} GFLOPs at {img_size}x{img_size}", gflops


class DetectorSummary(ModelSummary):
    """Lightning's `ModelSummary` headed by the model's name, with its GFLOPs as Total Flops.

    Args:
        max_depth: Depth of the module tree shown (Lightning's meaning; 0 shows nothing).
        **summarize_kwargs: Passed on to Lightning's table.
    """

    def __init__(self, max_depth: int = 1, **summarize_kwargs: Any) -> None:
        super().__init__(max_depth=max_depth, **summarize_kwargs)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Prints the title line and the table (global rank 0)."""
        if not self._max_depth:
            return
        if not trainer.is_global_zero:
            return
        model_summary = self._summary(trainer, pl_module)
        title, gflops = summary_title(pl_module)
        rank_zero_info(title)  # Lightning's logger, shown where its table is
        self.summarize(
            model_summary._get_summary_data(),
            model_summary.total_parameters,
            model_summary.trainable_parameters,
            model_summary.model_size,
            model_summary.total_training_modes,
            total_flops=0 if gflops != gflops else int(gflops * 1e9),
            **self._summarize_kwargs,
        )
