"""Starting a model from another run's weights (``init_from=PATH``): every tensor that fits.

The source is a yoloz training checkpoint (read with ``weights_only=True``; its EMA weights
when it has them) or an official YOLOv5 checkpoint (`yoloz.models.yolov5_import`). Every
tensor of the new model whose name and shape match a source tensor is loaded; the others keep
their initial values and are reported, in one INFO line when (nearly) all fit and in a WARNING
when fewer than `MIN_LOADED_FRACTION` of the model's tensors did (most likely another
architecture: ``init_from=yolov5s.pt`` wants ``model=yolov5_s``). Anchors are a layout
decision, not a weight: they are taken from the source only when its levels and anchor counts
equal the new model's.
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
#: Below this fraction of the model's tensors loaded, `init_from` warns instead of informing.
MIN_LOADED_FRACTION = 0.5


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
        source_model: The source's model (its preset name), when known.
    """

    source: str
    kind: str
    loaded: int
    total: int
    skipped: list[str] = field(default_factory=list)
    anchors: bool = False
    source_model: str | None = None

    def line(self) -> str:
        """One log line: counts, the first skipped names and where the anchors come from."""
        text = f"init_from {self.source} ({self.kind}): loaded {self.loaded}/{self.total} tensors"
        if self.skipped:
            shown = ", ".join(self.skipped[:SHOWN_SKIPPED])
            more = f", ... (+{len(self.skipped) - SHOWN_SKIPPED})" if len(self.skipped) > 5 else ""
            text += f"; {len(self.skipped)} skipped (name or shape differ): {shown}{more}"
        anchors = "from the checkpoint" if self.anchors else "the new model's (layouts differ)"
        return f"{text}; anchors: {anchors}"

    @property
    def mostly_skipped(self) -> bool:
        """Whether fewer than `MIN_LOADED_FRACTION` of the model's tensors were loaded."""
        return self.loaded < MIN_LOADED_FRACTION * self.total

    def warning(self, model_name: str | None = None) -> str:
        """The line of a mostly skipped transfer: `line`, and the model the source is of.

        Args:
            model_name: The new model's preset, to tell it apart from the source's.
        """
        text = f"{self.line()}; most of the model starts from scratch"
        source = self.source_model
        if source and source != model_name:
            return f"{text}: the checkpoint holds a {source} (model={source} loads it all)"
        return f"{text}: does the checkpoint hold another architecture?"


def source_weights(
    path: str | Path,
) -> tuple[dict[str, torch.Tensor], list[int], str, str | None]:
    """Reads the detector weights of a yoloz or YOLOv5 checkpoint.

    Returns:
        The state dict with `Detector` names, the source's detection levels, its kind and its
        model's name (the preset, when the checkpoint says).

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
        return state, list(model.levels), f"YOLOv5 {source.preset}", source.preset
    ckpt = validate_checkpoint(ckpt, path)
    weights = ckpt["state_dict"]
    ema = {k[len("ema.module.") :]: v for k, v in weights.items() if k.startswith("ema.module.")}
    raw = {k[len("model.") :]: v for k, v in weights.items() if k.startswith("model.")}
    model_cfg = ckpt["hyper_parameters"].get("model") or {}
    levels = check_levels(model_cfg.get("levels", [3, 4, 5]))
    name = model_cfg.get("name") if isinstance(model_cfg.get("name"), str) else None
    return (ema, levels, "yoloz, EMA weights", name) if ema else (raw, levels, "yoloz", name)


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
    `TransferReport.line` at INFO, or `TransferReport.warning` as a WARNING when fewer than
    `MIN_LOADED_FRACTION` of the tensors were loaded.

    Args:
        model: The new detector (changed in place).
        path: A yoloz ``.ckpt`` or a YOLOv5 ``.pt`` file.

    Returns:
        The report.

    Raises:
        CheckpointError: If the file is missing, unsafe, of neither kind, or nothing fits.
    """
    state, levels, kind, source_model = source_weights(path)
    skipped, anchors = load_matching(model, state, levels)
    total = sum(1 for key in model.state_dict() if key != "head.stride")
    loaded = total - len(skipped)
    report = TransferReport(str(path), kind, loaded, total, skipped, anchors, source_model)
    if report.loaded == 0:
        raise CheckpointError(f"{path}: no tensor of the checkpoint fits the model")
    if report.mostly_skipped:
        log.warning(report.warning(model.config.get("name")))
    else:
        log.info(report.line())
    return report
