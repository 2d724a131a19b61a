"""What an export is checked on, and the check: calibration and self-check images, `self_check`.

`calibration_images` letterboxes the first training images of ``calib=`` (a ``data.yaml``, an
image folder or ``synthetic``) for int8 calibration; `check_images` gives the self-check's
inputs (those images, else seeded synthetic cone scenes). `self_check` runs the written export
in its runtime and compares it with PyTorch within a tolerance per precision.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torchvision.ops import box_iou

from yoloz.data.augment import letterbox
from yoloz.data.dataset import read_image, to_chw_rgb
from yoloz.data.formats.yolo import list_images, load_data_config
from yoloz.data.synthetic import ensure_synthetic_dataset, render_scene
from yoloz.errors import ConfigError
from yoloz.export.runtime import load_runtime

#: Self-check tolerance on ``max |runtime - torch| / (1 + |torch|)`` of the decoded output.
TOLERANCE = {"fp32": 1e-4, "fp16": 2e-2}


#: int8: tolerance on the mean absolute difference of the probability columns (obj, classes).
INT8_MEAN_PROB_TOLERANCE = 0.02


#: In-graph NMS: largest share of PyTorch's detections the runtime may lack (ties, cut-offs).
NMS_UNMATCHED_TOLERANCE = 0.02


#: Images the self-check runs.
CHECK_IMAGES = 4


def _image_paths(calib: str | os.PathLike | None, count: int) -> list[Path]:
    """The first ``count`` sorted training images of ``calib`` (data.yaml, folder, synthetic)."""
    if calib is None:
        raise ConfigError("int8=true needs calib=data.yaml (or an image folder, or synthetic)")
    if str(calib) == "synthetic":
        calib = ensure_synthetic_dataset()
    path = Path(calib).expanduser()
    if not path.exists():
        raise ConfigError(f"calib={path}: no such file or folder")
    if path.suffix in (".yaml", ".yml"):
        data = load_data_config(path)
        sources = data.splits.get("train") or next(iter(data.splits.values()), [])
        images, _ = list_images(sources)
    else:
        images, _ = list_images([path])
    if not images:
        raise ConfigError(f"calib={path}: no images found")
    return images[:count]


def _letterboxed(image_bgr: np.ndarray, shape: tuple[int, int], multiple: int, fit: bool) -> Tensor:
    """A BGR image letterboxed for the export input: float ``[3, H, W]`` RGB in 0..1.

    ``fit``: letterbox into ``shape`` exactly (fixed exports); else long side ``max(shape)``
    with minimal padding (dynamic exports), as the Predictor does.
    """
    if fit:
        img, _, _ = letterbox(image_bgr, shape, auto=False)
    else:
        img, _, _ = letterbox(image_bgr, max(shape), auto=True, stride=multiple)
    return to_chw_rgb(img).float() / 255.0


def calibration_images(
    calib: str | os.PathLike | None,
    count: int,
    shape: tuple[int, int],
    model: nn.Module,
    dynamic: bool,
) -> list[Tensor]:
    """Calibration inputs: float ``[1, 3, H, W]`` letterboxed training images."""
    multiple = int(model.size_divisibility)
    return [
        _letterboxed(read_image(p), shape, multiple, fit=not dynamic)[None]
        for p in _image_paths(calib, int(count))
    ]


def check_images(
    calib: str | os.PathLike | None,
    shape: tuple[int, int],
    model: nn.Module,
    dynamic: bool,
    count: int = CHECK_IMAGES,
) -> list[Tensor]:
    """Self-check inputs ``[1, 3, H, W]``: calibration images, else synthetic cone scenes.

    Without ``calib``, ``count`` scenes of the synthetic-cone renderer (seeded, drawn in
    memory at the export's aspect ratio) stand in for real images.
    """
    if calib is not None:
        return calibration_images(calib, count, shape, model, dynamic)
    multiple = int(model.size_divisibility)
    rng = np.random.default_rng(0)
    height, width = shape
    scenes = [
        render_scene(rng, width=max(width, 64), height=max(height, 64))[0] for _ in range(count)
    ]
    return [_letterboxed(img, shape, multiple, fit=not dynamic)[None] for img in scenes]


def self_check(
    model: nn.Module, folder: Path, images: Sequence[Tensor], device: torch.device
) -> dict[str, Any]:
    """Compares the exported model's outputs with PyTorch's on ``images``.

    fp32 and fp16: the largest ``|runtime - torch| / (1 + |torch|)`` over the decoded
    ``[1, N, 5 + nc]`` (boxes in pixels, probabilities) must stay within `TOLERANCE`. int8:
    the mean absolute difference of the probability columns must stay within
    `INT8_MEAN_PROB_TOLERANCE` (quantisation moves every output a little; the mAP it loses is
    measured with ``yoloz-test``). In-graph NMS: the share of PyTorch's detections without a
    twin in the runtime's (`nms_disagreement`) must stay within `NMS_UNMATCHED_TOLERANCE`
    (equal scores may be ordered, or cut at ``max_det``, differently).

    Returns:
        ``{"images", "max_abs_diff", "max_rel_diff", "mean_prob_diff", "tolerance",
        "passed"}``.

    Raises:
        ConfigError: If the difference exceeds the tolerance.
    """
    runtime = load_runtime(folder, device=device, allow_nms=True)
    reference = copy.deepcopy(model).float().to(device).eval()
    max_abs = max_rel = mean_prob = unmatched = 0.0
    with torch.no_grad():
        for image in images:
            x = image.to(device)
            expected = reference(x).float()
            got = runtime(x)
            if got.shape != expected.shape:
                raise ConfigError(
                    f"{runtime.path}: output shape {list(got.shape)} differs from PyTorch's "
                    f"{list(expected.shape)}"
                )
            if runtime.nms:
                for rows, eager in zip(got.cpu(), expected.cpu(), strict=True):
                    unmatched_share, worst = nms_disagreement(rows, eager)
                    unmatched = max(unmatched, unmatched_share)
                    max_abs = max(max_abs, worst)
                continue
            diff = (got - expected).abs()
            max_abs = max(max_abs, float(diff.max()))
            max_rel = max(max_rel, float((diff / (1 + expected.abs())).max()))
            mean_prob = max(mean_prob, float(diff[..., 4:].mean()))
    precision = runtime.precision
    if runtime.nms:
        measure, tolerance, value = "nms_unmatched", NMS_UNMATCHED_TOLERANCE, unmatched
    elif precision == "int8":
        measure, tolerance, value = "mean_prob_diff", INT8_MEAN_PROB_TOLERANCE, mean_prob
    else:
        measure, tolerance, value = "max_rel_diff", TOLERANCE[precision], max_rel
    result = {
        "images": len(images),
        "max_abs_diff": max_abs,
        "max_rel_diff": max_rel,
        "mean_prob_diff": mean_prob,
        "nms_unmatched": unmatched,
        "tolerance": tolerance,
        "measure": measure,
        "passed": value <= tolerance,
    }
    if not result["passed"]:
        raise ConfigError(
            f"{runtime.path}: self-check failed, {result['measure']} {value:.3g} > "
            f"{tolerance:g} against PyTorch on {len(images)} images"
        )
    return result


def nms_disagreement(rows: Tensor, expected: Tensor) -> tuple[float, float]:
    """How far two ``[max_det, 6]`` NMS outputs disagree, ignoring the order of equal scores.

    A PyTorch detection has a twin when a runtime row of the same class overlaps it with IoU
    above 0.99 and a score within 1e-3 (each row twins once, greedily by score).

    Returns:
        ``(share of PyTorch's detections without a twin, largest |difference| of twins)``.
    """
    got, want = rows[rows[:, 4] > 0], expected[expected[:, 4] > 0]
    if len(want) == 0:
        return (0.0 if len(got) == 0 else 1.0), 0.0
    if len(got) == 0:
        return 1.0, 0.0
    iou = box_iou(want[:, :4], got[:, :4])
    close = (
        (iou > 0.99)
        & (want[:, None, 5] == got[None, :, 5])
        & ((want[:, None, 4] - got[None, :, 4]).abs() <= 1e-3)
    )
    taken = torch.zeros(len(got), dtype=torch.bool)
    missing, worst = 0, 0.0
    for i in range(len(want)):
        candidates = (close[i] & ~taken).nonzero().flatten()
        if len(candidates) == 0:
            missing += 1
            continue
        j = int(candidates[0])
        taken[j] = True
        worst = max(worst, float((want[i] - got[j]).abs().max()))
    return missing / len(want), worst
