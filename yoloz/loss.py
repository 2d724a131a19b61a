"""The YOLOv5 (v6) training loss: target assignment, CIoU box loss, BCE objectness and classes.

The numbers equal YOLOv5 v6's loss for the same raw head outputs, anchors and targets. The
assignment works on every level independently:

1. A target matches an anchor when ``max(r, 1/r) < anchor_t`` for both the width and the height
   ratio ``r`` of target to anchor (in grid units).
2. Every match is placed in the cell holding its centre and in up to two neighbouring cells: the
   left (upper) neighbour when the fractional part of the grid x (y) is below 0.5, the right
   (lower) neighbour when the fractional part of the grid x (y) measured from the right (bottom)
   border is below 0.5; cells of the outer ring of the grid get no neighbour on the outside.
3. Predictions decode as ``xy = 2 sigmoid(t) - 0.5`` (relative to the cell) and
   ``wh = (2 sigmoid(t))^2 anchor``; the box loss is ``1 - CIoU``, averaged over the assignments.
4. The objectness target of an assigned cell is its detached IoU clamped at 0; when several
   assignments share a cell, the last one in assignment order wins (order: offset, then anchor,
   then target). Objectness BCE is averaged over all cells of a level and weighted by the level's
   balance; class BCE (targets ``1 - eps/2`` and ``eps/2`` under label smoothing ``eps``) is only
   computed with more than one class.
5. ``total = (box * box_gain + obj * obj_gain + cls * cls_gain) * batch_size``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from yoloz.schema import hyp_defaults

#: YOLOv5's objectness balance for three levels.
BALANCE_3_LEVELS: tuple[float, ...] = (4.0, 1.0, 0.4)
#: YOLOv5's balance for any other number of levels (its first ``L`` entries are used).
BALANCE_OTHER_LEVELS: tuple[float, ...] = (4.0, 1.0, 0.25, 0.06, 0.02)

#: Cell offsets of the centre cell and the four candidate neighbours, in grid units. A positive
#: offset is subtracted from the centre, so (0.5, 0) reaches the left neighbour.
_NEIGHBOUR_OFFSET = 0.5
_OFFSETS = (
    (0.0, 0.0),
    (_NEIGHBOUR_OFFSET, 0.0),
    (0.0, _NEIGHBOUR_OFFSET),
    (-_NEIGHBOUR_OFFSET, 0.0),
    (0.0, -_NEIGHBOUR_OFFSET),
)


def default_balance(num_levels: int) -> list[float]:
    """Objectness loss weights per detection level, keyed on the number of levels as in YOLOv5.

    Three levels get ``[4.0, 1.0, 0.4]``; one, two, four or five levels get the first entries
    of ``[4.0, 1.0, 0.25, 0.06, 0.02]`` (so four levels give ``[4.0, 1.0, 0.25, 0.06]``). The
    weights follow the level's position (finest first), not its stride, so an exclusive
    ``[2, 3, 4]`` model uses the three-level weights.

    Args:
        num_levels: Number of detection levels.

    Returns:
        One weight per level, finest level first.

    Raises:
        ValueError: For fewer than one or more than five levels (pass ``balance`` explicitly).
    """
    if num_levels == 3:
        return list(BALANCE_3_LEVELS)
    if not 1 <= num_levels <= len(BALANCE_OTHER_LEVELS):
        raise ValueError(
            f"no default objectness balance for {num_levels} detection levels; "
            f"pass balance=[...] with {num_levels} weights"
        )
    return list(BALANCE_OTHER_LEVELS[:num_levels])


def scaled_loss_gains(
    hyp: Mapping[str, float], num_levels: int, num_classes: int, img_size: int
) -> dict[str, float]:
    """Scales the loss gains of a hyperparameter set to a model, as YOLOv5's training does.

    ``box *= 3 / L``, ``cls *= nc / 80 * 3 / L``, ``obj *= (img_size / 640)^2 * 3 / L``.

    Args:
        hyp: Hyperparameters holding ``box``, ``obj`` and ``cls`` gains.
        num_levels: Number of detection levels ``L``.
        num_classes: Number of classes ``nc``.
        img_size: Training image size in pixels.

    Returns:
        ``{"box": ..., "obj": ..., "cls": ...}``, the gains to pass to `YoloLoss`.
    """
    level_scale = 3.0 / num_levels
    return {
        "box": float(hyp["box"]) * level_scale,
        "obj": float(hyp["obj"]) * (img_size / 640) ** 2 * level_scale,
        "cls": float(hyp["cls"]) * num_classes / 80 * level_scale,
    }


def smooth_bce_targets(label_smoothing: float) -> tuple[float, float]:
    """Positive and negative class targets for BCE under label smoothing ``eps``.

    Returns:
        ``(1 - eps / 2, eps / 2)``.
    """
    return 1.0 - 0.5 * label_smoothing, 0.5 * label_smoothing


def bbox_ciou(box1: Tensor, box2: Tensor, eps: float = 1e-7) -> Tensor:
    """Complete IoU of paired boxes given as centre and size.

    The small constant enters where YOLOv5 puts it (heights, union, enclosing diagonal and the
    aspect term's weight), so values agree with it to float64 precision;
    ``torchvision.ops.complete_box_iou_loss`` places it differently.

    Args:
        box1: Predicted boxes ``[n, 4]`` as (cx, cy, w, h).
        box2: Target boxes ``[n, 4]`` as (cx, cy, w, h), same units.
        eps: Small constant against division by zero.

    Returns:
        CIoU ``[n]``; the aspect-ratio weight ``alpha`` carries no gradient.
    """
    (x1, y1, w1, h1), (x2, y2, w2, h2) = box1.unbind(-1), box2.unbind(-1)
    b1_x1, b1_x2, b1_y1, b1_y2 = x1 - w1 / 2, x1 + w1 / 2, y1 - h1 / 2, y1 + h1 / 2
    b2_x1, b2_x2, b2_y1, b2_y2 = x2 - w2 / 2, x2 + w2 / 2, y2 - h2 / 2, y2 + h2 / 2

    inter = (torch.minimum(b1_x2, b2_x2) - torch.maximum(b1_x1, b2_x1)).clamp(0) * (
        torch.minimum(b1_y2, b2_y2) - torch.maximum(b1_y1, b2_y1)
    ).clamp(0)
    w1, h1 = b1_x2 - b1_x1, b1_y2 - b1_y1 + eps
    w2, h2 = b2_x2 - b2_x1, b2_y2 - b2_y1 + eps
    union = w1 * h1 + w2 * h2 - inter + eps
    iou = inter / union

    enclose_w = torch.maximum(b1_x2, b2_x2) - torch.minimum(b1_x1, b2_x1)
    enclose_h = torch.maximum(b1_y2, b2_y2) - torch.minimum(b1_y1, b2_y1)
    diagonal2 = enclose_w**2 + enclose_h**2 + eps
    centre_dist2 = ((b2_x1 + b2_x2 - b1_x1 - b1_x2) ** 2 + (b2_y1 + b2_y2 - b1_y1 - b1_y2) ** 2) / 4
    v = (4 / math.pi**2) * (torch.atan(w2 / h2) - torch.atan(w1 / h1)) ** 2
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (centre_dist2 / diagonal2 + v * alpha)


@dataclass
class LevelTargets:
    """Assignments of one detection level, in YOLOv5's assignment order.

    Attributes:
        image: Image index in the batch ``[n]`` (int64).
        anchor: Anchor index ``[n]`` (int64).
        grid_y: Cell row ``[n]`` (int64).
        grid_x: Cell column ``[n]`` (int64).
        box: Target box ``[n, 4]``: centre relative to the cell's corner, size, in grid units.
        anchor_wh: Anchor size of each assignment ``[n, 2]`` in grid units.
        cls: Class index ``[n]`` (int64).
    """

    image: Tensor
    anchor: Tensor
    grid_y: Tensor
    grid_x: Tensor
    box: Tensor
    anchor_wh: Tensor
    cls: Tensor

    def __len__(self) -> int:
        return int(self.image.shape[0])


def assign_level_targets(
    targets: Tensor, anchors_grid: Tensor, grid_hw: tuple[int, int], anchor_t: float
) -> LevelTargets:
    """Assigns targets to anchors and cells of one level (YOLOv5's ``build_targets``).

    Args:
        targets: ``[N, 6]`` = (image index, class, cx, cy, w, h) normalised to the image.
        anchors_grid: Anchor sizes of the level ``[A, 2]`` in grid units (pixels / stride).
        grid_hw: Grid height and width ``(H, W)``.
        anchor_t: Upper bound of the width/height ratio between target and anchor.

    Returns:
        The level's assignments, ordered by offset (centre, left, up, right, down), then anchor,
        then target; this order decides which assignment writes a shared objectness cell.
    """
    grid_h, grid_w = grid_hw
    device, dtype = targets.device, targets.dtype
    grid_size = torch.tensor([grid_w, grid_h], device=device, dtype=dtype)
    gxy_all = targets[:, 2:4] * grid_size
    gwh_all = targets[:, 4:6] * grid_size

    ratio = gwh_all[None] / anchors_grid[:, None].to(dtype)  # [A, N, 2]
    matched = torch.maximum(ratio, 1.0 / ratio).amax(dim=2) < anchor_t  # [A, N]
    anchor_idx, target_idx = matched.nonzero(as_tuple=True)  # anchor-major order

    gxy = gxy_all[target_idx]
    gxy_inverse = grid_size - gxy
    near_low = (gxy % 1 < _NEIGHBOUR_OFFSET) & (gxy > 1)  # [M, 2]: left, up
    near_high = (gxy_inverse % 1 < _NEIGHBOUR_OFFSET) & (gxy_inverse > 1)  # [M, 2]: right, down
    keep = torch.stack(
        (
            torch.ones_like(near_low[:, 0]),
            near_low[:, 0],
            near_low[:, 1],
            near_high[:, 0],
            near_high[:, 1],
        )
    )  # [5, M]
    offset_idx, match_idx = keep.nonzero(as_tuple=True)  # offset-major order

    offsets = torch.tensor(_OFFSETS, device=device, dtype=dtype)[offset_idx]
    anchor_idx, target_idx, gxy = anchor_idx[match_idx], target_idx[match_idx], gxy[match_idx]
    cell = (gxy - offsets).long()
    cell_x = cell[:, 0].clamp(0, grid_w - 1)
    cell_y = cell[:, 1].clamp(0, grid_h - 1)
    cell_xy = torch.stack((cell_x, cell_y), dim=1).to(dtype)

    chosen = targets[target_idx]
    return LevelTargets(
        image=chosen[:, 0].long(),
        anchor=anchor_idx,
        grid_y=cell_y,
        grid_x=cell_x,
        box=torch.cat((gxy - cell_xy, gwh_all[target_idx]), dim=1),
        anchor_wh=anchors_grid.to(dtype)[anchor_idx],
        cls=chosen[:, 1].long(),
    )


def last_write_mask(flat_index: Tensor) -> Tensor:
    """Marks, for every repeated index, only its last occurrence.

    Writing only the marked entries gives the result of sequential assignment (last write wins)
    deterministically on every device.

    Args:
        flat_index: Indices ``[n]`` (int64).

    Returns:
        Boolean mask ``[n]``.
    """
    order = torch.argsort(flat_index, stable=True)
    ordered = flat_index[order]
    last_of_run = torch.ones_like(ordered, dtype=torch.bool)
    last_of_run[:-1] = ordered[1:] != ordered[:-1]
    mask = torch.zeros_like(last_of_run)
    mask[order[last_of_run]] = True
    return mask


class YoloLoss(nn.Module):
    """YOLOv5 v6 loss for anchor-based heads with any number of levels and anchors.

    Args:
        num_classes: Number of classes ``nc``.
        anchors: Anchor sizes ``[L, A, 2]`` in input pixels, level order (finest first).
        strides: Stride of each level ``[L]`` in pixels.
        box: Box loss gain.
        obj: Objectness loss gain.
        cls: Class loss gain.
        anchor_t: Upper bound of the width/height ratio between a target and its anchors.
        label_smoothing: Class label smoothing ``eps`` (targets ``1 - eps/2`` and ``eps/2``).
        balance: Objectness weights per level; `default_balance` when None.

    ``box`` to ``label_smoothing`` default (None) to the ``hyp`` value of the same name
    (`yoloz.schema.hyp_defaults`), unscaled; `from_hyp` scales the gains to the model.

    Call with ``preds`` (list of ``[B, A, H, W, 5 + nc]`` raw maps, level order) and ``targets``
    ``[N, 6]`` = (image index, class, cx, cy, w, h) normalised; returns
    ``(total, parts)`` with ``total`` a scalar ``(box + obj + cls) * B`` and ``parts`` the
    detached ``[3]`` tensor ``(box, obj, cls)`` after the gains. Half-precision predictions are
    evaluated in float32; float64 stays float64.
    """

    anchors: Tensor
    strides: Tensor

    def __init__(
        self,
        num_classes: int,
        anchors: Tensor | Sequence,
        strides: Tensor | Sequence[int],
        box: float | None = None,
        obj: float | None = None,
        cls: float | None = None,
        anchor_t: float | None = None,
        label_smoothing: float | None = None,
        balance: Sequence[float] | None = None,
    ) -> None:
        super().__init__()
        hyp = hyp_defaults()
        box = hyp["box"] if box is None else box
        obj = hyp["obj"] if obj is None else obj
        cls = hyp["cls"] if cls is None else cls
        anchor_t = hyp["anchor_t"] if anchor_t is None else anchor_t
        label_smoothing = hyp["label_smoothing"] if label_smoothing is None else label_smoothing
        anchors_t = torch.as_tensor(anchors, dtype=torch.float32).clone()
        strides_t = torch.as_tensor(strides, dtype=torch.float32).clone().flatten()
        if anchors_t.ndim != 3 or anchors_t.shape[-1] != 2:
            raise ValueError(f"anchors must be [levels, anchors, 2], got {tuple(anchors_t.shape)}")
        if strides_t.numel() != anchors_t.shape[0]:
            raise ValueError(
                f"{strides_t.numel()} strides given for {anchors_t.shape[0]} anchor levels"
            )
        num_levels = anchors_t.shape[0]
        balance = default_balance(num_levels) if balance is None else [float(b) for b in balance]
        if len(balance) != num_levels:
            raise ValueError(f"balance has {len(balance)} weights for {num_levels} levels")
        self.num_classes = int(num_classes)
        self.num_levels = num_levels
        self.num_anchors = anchors_t.shape[1]
        self.box_gain, self.obj_gain, self.cls_gain = float(box), float(obj), float(cls)
        self.anchor_t = float(anchor_t)
        self.label_smoothing = float(label_smoothing)
        self.cls_pos, self.cls_neg = smooth_bce_targets(self.label_smoothing)
        self.balance = balance
        # Not persistent: the model's head owns the anchors that go into checkpoints.
        self.register_buffer("anchors", anchors_t, persistent=False)
        self.register_buffer("strides", strides_t, persistent=False)

    @classmethod
    def from_hyp(
        cls,
        hyp: Mapping[str, float],
        num_classes: int,
        anchors: Tensor | Sequence,
        strides: Tensor | Sequence[int],
        img_size: int,
        balance: Sequence[float] | None = None,
    ) -> YoloLoss:
        """Builds the loss from a hyperparameter set with YOLOv5's per-model gain scaling.

        Args:
            hyp: ``box``, ``obj``, ``cls``, ``anchor_t``, ``label_smoothing`` and
                ``balance`` of a complete hyp (`yoloz.schema.complete_hyp`).
            num_classes: Number of classes.
            anchors: ``[L, A, 2]`` anchors in pixels.
            strides: ``[L]`` strides.
            img_size: Training image size (scales the objectness gain).
            balance: Objectness weights per level; overrides ``hyp["balance"]``.

        Returns:
            The configured loss.
        """
        num_levels = len(strides)
        gains = scaled_loss_gains(hyp, num_levels, num_classes, img_size)
        if balance is None:
            balance = hyp["balance"]
        return cls(
            num_classes,
            anchors,
            strides,
            box=gains["box"],
            obj=gains["obj"],
            cls=gains["cls"],
            anchor_t=float(hyp["anchor_t"]),
            label_smoothing=float(hyp["label_smoothing"]),
            balance=balance,
        )

    @torch.no_grad()
    def set_anchors(self, anchors: Tensor) -> None:
        """Replaces the anchors (pixels, ``[L, A, 2]``), e.g. after auto-anchor."""
        anchors = torch.as_tensor(anchors, dtype=self.anchors.dtype, device=self.anchors.device)
        if anchors.shape != self.anchors.shape:
            raise ValueError(
                f"anchors shape {tuple(anchors.shape)} differs from {tuple(self.anchors.shape)}"
            )
        self.anchors.copy_(anchors)

    def build_targets(self, preds: Sequence[Tensor], targets: Tensor) -> list[LevelTargets]:
        """Assigns the targets on every level.

        Args:
            preds: Raw maps ``[B, A, H, W, 5 + nc]`` per level (only their shapes are used).
            targets: ``[N, 6]`` normalised targets.

        Returns:
            One `LevelTargets` per level.
        """
        anchors_grid = self.anchors.to(targets) / self.strides.to(targets)[:, None, None]
        return [
            assign_level_targets(targets, anchors_grid[i], tuple(p.shape[2:4]), self.anchor_t)
            for i, p in enumerate(preds)
        ]

    def forward(self, preds: Sequence[Tensor], targets: Tensor) -> tuple[Tensor, Tensor]:
        """Computes the loss; see the class docstring for shapes."""
        self._check_inputs(preds, targets)
        dtype = torch.promote_types(preds[0].dtype, torch.float32)
        preds = [p.to(dtype) for p in preds]
        targets = targets.to(device=preds[0].device, dtype=dtype)
        batch_size = preds[0].shape[0]

        zero = preds[0].new_zeros(())
        loss_box, loss_obj, loss_cls = zero, zero, zero
        for level, (pred, assigned) in enumerate(
            zip(preds, self.build_targets(preds, targets), strict=True)
        ):
            tobj = torch.zeros(pred.shape[:4], dtype=dtype, device=pred.device)
            if len(assigned):
                box, score, cls = self._assigned_terms(pred, assigned)
                loss_box = loss_box + box
                loss_cls = loss_cls + cls
                self._write_objectness(tobj, assigned, score)
            obj = F.binary_cross_entropy_with_logits(pred[..., 4], tobj)
            loss_obj = loss_obj + obj * self.balance[level]

        loss_box = loss_box * self.box_gain
        loss_obj = loss_obj * self.obj_gain
        loss_cls = loss_cls * self.cls_gain
        total = (loss_box + loss_obj + loss_cls) * batch_size
        return total, torch.stack((loss_box, loss_obj, loss_cls)).detach()

    def _assigned_terms(
        self, pred: Tensor, assigned: LevelTargets
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Box loss, objectness targets ``[n]`` and class loss of one level's assignments."""
        picked = pred[assigned.image, assigned.anchor, assigned.grid_y, assigned.grid_x]
        pxy = picked[:, 0:2].sigmoid() * 2 - 0.5
        pwh = (picked[:, 2:4].sigmoid() * 2) ** 2 * assigned.anchor_wh
        iou = bbox_ciou(torch.cat((pxy, pwh), dim=1), assigned.box)
        loss_box = (1.0 - iou).mean()
        score = iou.detach().clamp(0)
        if self.num_classes > 1:
            cls_target = torch.full_like(picked[:, 5:], self.cls_neg)
            cls_target[torch.arange(len(assigned), device=pred.device), assigned.cls] = self.cls_pos
            loss_cls = F.binary_cross_entropy_with_logits(picked[:, 5:], cls_target)
        else:
            loss_cls = pred.new_zeros(())
        return loss_box, score, loss_cls

    @staticmethod
    def _write_objectness(tobj: Tensor, assigned: LevelTargets, score: Tensor) -> None:
        """Writes IoU scores into ``tobj`` ``[B, A, H, W]``; the last of shared cells wins."""
        _, num_anchors, grid_h, grid_w = tobj.shape
        flat = (
            (assigned.image * num_anchors + assigned.anchor) * grid_h + assigned.grid_y
        ) * grid_w + assigned.grid_x
        winners = last_write_mask(flat)
        tobj.view(-1)[flat[winners]] = score[winners]

    def _check_inputs(self, preds: Sequence[Tensor], targets: Tensor) -> None:
        if len(preds) != self.num_levels:
            raise ValueError(f"got {len(preds)} prediction levels, the loss has {self.num_levels}")
        expected_channels = 5 + self.num_classes
        for level, pred in enumerate(preds):
            if pred.ndim != 5 or pred.shape[1] != self.num_anchors:
                raise ValueError(
                    f"level {level}: predictions must be [B, {self.num_anchors}, H, W, "
                    f"{expected_channels}], got {tuple(pred.shape)}"
                )
            if pred.shape[-1] != expected_channels:
                raise ValueError(
                    f"level {level}: last dimension is {pred.shape[-1]}, expected "
                    f"5 + num_classes = {expected_channels}"
                )
        if targets.ndim != 2 or targets.shape[1] != 6:
            raise ValueError(f"targets must be [N, 6], got {tuple(targets.shape)}")
