"""Starting a model from another run's weights (``init_from=PATH``): every tensor that fits.

The source is a yoloz training checkpoint (read with ``weights_only=True``; its EMA weights
when it has them) or an official YOLOv5 checkpoint (`yoloz.models.yolov5_import`). Every
tensor of the new model whose name and shape match a source tensor is loaded; the others keep
their initial values and are reported. Anchors are a layout decision, not a weight: they are
taken from the source only when its levels and anchor counts equal the new model's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch

from yoloz.checkpoint import safe_load, validate_checkpoint
from yoloz.errors import CheckpointError
from yoloz.models.builder import build_model
from yoloz.models.detector import Detector
from yoloz.models.levels import check_levels
from yoloz.models.yolov5_import import read_yolov5, yolov5_to_yoloz

log = logging.getLogger(__name__)

#: Head entries handled as a layout, not loaded by name (anchors) or never loaded (strides).
LAYOUT_KEYS = ("head.anchors", "head.stride")
#: How many skipped names the report line shows.
SHOWN_SKIPPED = 5


@dataclass
class TransferReport:
    """What `init_from` loaded.

    Attributes:
        source: The file.
        kind: ``"yoloz"``, ``"yoloz (EMA)"`` or ``"YOLOv5 <preset>"``.
        loaded: Number of tensors loaded (the anchors included when taken).
        total: Number of tensors of the new model.
        skipped: Names of the new model's tensors left at their initial values.
        anchors: Whether the anchors came from the source.
    """

    source: str
    kind: str
    loaded: int
    total: int
    skipped: list[str] = field(default_factory=list)
    anchors: bool = False

    def line(self) -> str:
        """One log line: counts, the first skipped names and where the anchors come from."""
        text = f"init_from {self.source} ({self.kind}): loaded {self.loaded}/{self.total} tensors"
        if self.skipped:
            shown = ", ".join(self.skipped[:SHOWN_SKIPPED])
            more = f", ... (+{len(self.skipped) - SHOWN_SKIPPED})" if len(self.skipped) > 5 else ""
            text += f"; {len(self.skipped)} skipped (name or shape differ): {shown}{more}"
        anchors = "from the checkpoint" if self.anchors else "the new model's (layouts differ)"
        return f"{text}; anchors: {anchors}"


def source_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], list[int], str]:
    """Reads the detector weights of a yoloz or YOLOv5 checkpoint.

    Returns:
        The state dict with `Detector` names, the source's detection levels and its kind.

    Raises:
        CheckpointError: If the file is missing, unsafe, or neither kind of checkpoint.
    """
    try:
        ckpt = safe_load(path)
    except CheckpointError as exc:
        if "refused to load" not in str(exc):
            raise
        source = read_yolov5(path)  # raises its own error for a pickle that is no YOLOv5 file
        model = build_model(source.preset, source.num_classes)
        state = yolov5_to_yoloz(source.state, model, path)
        state["head.anchors"] = source.anchors
        return state, list(model.levels), f"YOLOv5 {source.preset}"
    ckpt = validate_checkpoint(ckpt, path)
    weights = ckpt["state_dict"]
    ema = {k[len("ema.module.") :]: v for k, v in weights.items() if k.startswith("ema.module.")}
    raw = {k[len("model.") :]: v for k, v in weights.items() if k.startswith("model.")}
    model_cfg = ckpt["hyper_parameters"].get("model") or {}
    levels = check_levels(model_cfg.get("levels", [3, 4, 5]))
    return (ema, levels, "yoloz, EMA weights") if ema else (raw, levels, "yoloz")


def load_matching(
    model: Detector,
    state: dict[str, torch.Tensor],
    source_levels: list[int] | None = None,
) -> tuple[list[str], bool]:
    """Loads every tensor of ``state`` whose name and shape match one of ``model``'s.

    Args:
        model: The new detector (changed in place).
        state: Source tensors by `Detector` name.
        source_levels: The source's detection levels; the anchors are taken only when they
            equal ``model.levels`` and the anchor shapes match. None: never take them.

    Returns:
        The names of ``model``'s tensors that were not loaded, and whether the anchors were.
    """
    target = model.state_dict()
    loaded: dict[str, torch.Tensor] = {}
    skipped: list[str] = []
    for key, value in target.items():
        if key in LAYOUT_KEYS:
            continue
        source = state.get(key)
        if isinstance(source, torch.Tensor) and source.shape == value.shape:
            loaded[key] = source.to(value.dtype)
        else:
            skipped.append(key)
    model.load_state_dict(loaded, strict=False)
    anchors = state.get("head.anchors")
    take = (
        source_levels is not None
        and list(source_levels) == list(model.levels)
        and isinstance(anchors, torch.Tensor)
        and anchors.shape == model.anchors.shape
    )
    if take:
        model.set_anchors(anchors.float())
    elif "head.anchors" in target:
        skipped.append("head.anchors")
    return skipped, take


def init_from(model: Detector, path: str | Path) -> TransferReport:
    """Starts ``model`` from the weights of a yoloz or YOLOv5 checkpoint (``init_from=PATH``).

    Every tensor whose name and shape match is loaded (a yoloz checkpoint's EMA weights when
    it has them); anchors only when the layouts match (`load_matching`). Logs
    `TransferReport.line`.

    Args:
        model: The new detector (changed in place).
        path: A yoloz ``.ckpt`` or a YOLOv5 ``.pt`` file.

    Returns:
        The report.

    Raises:
        CheckpointError: If the file is missing, unsafe, of neither kind, or nothing fits.
    """
    state, levels, kind = source_weights(path)
    skipped, anchors = load_matching(model, state, levels)
    total = sum(1 for key in model.state_dict() if key != "head.stride")
    report = TransferReport(str(path), kind, total - len(skipped), total, skipped, anchors)
    if report.loaded == 0:
        raise CheckpointError(f"{path}: no tensor of the checkpoint fits the model")
    log.info(report.line())
    return report
