"""``yoloz-detect``: run a trained checkpoint on images, folders or videos.

Usage::

    yoloz-detect ckpt=runs/train/.../best.ckpt source=street.jpg
    yoloz-detect ckpt=best.ckpt source=frames/ conf_thres=0.4 out_dir=detections/
    yoloz-detect ckpt=best.ckpt source=lap.mp4 trainer=gpu
    yoloz-detect ckpt=runs/train/.../best_onnx source=frames/ backend=onnxruntime
    yoloz-detect ckpt=best.ckpt source=frames/ slice=true slice.size=640 slice.overlap=0.2

Writes into ``out_dir`` (default ``runs/detect/<time>``): each image annotated with boxes in
class colours (cones in their own colours, other datasets a fixed palette) under its own file
name, each video annotated as ``<name>.mp4``, one YOLO-format ``labels/<name>.txt`` per image
or video frame (``class cx cy w h``, normalised to the original image; ``save_conf=true`` adds
the confidence), ``crops/<class>/`` under ``save_crop=true`` and ``detections.json`` with the
file names and every box in original-image pixels. YOLOv5's options keep their names:
``classes=[0,2]``, ``save_txt``, ``save_conf``, ``save_crop``, ``hide_labels``, ``hide_conf``,
``line_width``. ``slice=true`` detects in overlapping tiles of ``slice.size`` original pixels
plus the whole image, merged by NMS (`yoloz.slicing`; the ``slice`` node of ``conf/detect.yaml``).

The work is `yoloz.inference`'s (`Predictor`, `list_sources`, `run_detection`); this module
only turns ``conf/detect.yaml`` into their arguments.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, ListConfig

from yoloz.cli.common import normalise_overrides, quiet_expected_warnings, report_errors
from yoloz.config import required, run_hydra
from yoloz.errors import ConfigError
from yoloz.inference import (
    DetectOptions,
    DetectSummary,
    Predictor,
    SourceError,
    list_sources,
    run_detection,
)
from yoloz.slicing import describe, slice_options

CONFIG_NAME = "detect"


def detect(cfg: DictConfig) -> DetectSummary:
    """Runs detection as configured by ``conf/detect.yaml`` and writes the outputs.

    Raises:
        CheckpointError: If the checkpoint is missing, unsafe or not a yoloz checkpoint.
        SourceError: If the source is missing or holds nothing readable.
        ConfigError: For an unset ``ckpt``/``source`` or an unusable device or threshold.
    """
    usage = "yoloz-detect ckpt=PATH source=IMAGE|FOLDER|VIDEO"
    ckpt = Path(str(required(cfg, "ckpt", usage))).expanduser()
    source = str(required(cfg, "source", usage))
    for key in ("conf_thres", "iou_thres"):
        if not 0.0 <= float(cfg[key]) <= 1.0:
            raise ConfigError(f"{key} must lie in [0, 1], got {cfg[key]}")
    items = list_sources(source)
    slicing = slice_options(cfg.get("slice"))
    predictor = Predictor.from_checkpoint(
        ckpt,
        device=cfg.device,
        half=bool(cfg.half),
        img_size=int(cfg.img_size) if cfg.img_size else None,
        conf_thres=float(cfg.conf_thres),
        iou_thres=float(cfg.iou_thres),
        max_det=int(cfg.max_det),
        agnostic=bool(cfg.agnostic_nms),
        classes=_classes(cfg.get("classes")),
        slice=slicing,
        backend=None if cfg.get("backend") in (None, "auto") else str(cfg.backend),
    )
    options = DetectOptions(
        save_images=bool(cfg.save_images),
        save_txt=bool(cfg.save_txt),
        save_conf=bool(cfg.save_conf),
        save_json=bool(cfg.save_json),
        save_crop=bool(cfg.save_crop),
        show_labels=not cfg.hide_labels,
        show_conf=not cfg.hide_conf,
        line_width=int(cfg.line_width) if cfg.line_width else None,
    )
    if predictor.classes is not None:
        unknown = sorted(set(predictor.classes) - set(range(len(predictor.class_names))))
        if unknown:
            raise ConfigError(
                f"classes={unknown} not in the model's {len(predictor.class_names)} classes "
                f"(0..{len(predictor.class_names) - 1}: {', '.join(predictor.class_names)})"
            )
    out_dir = Path(str(cfg.out_dir)).expanduser()
    extra = {
        "checkpoint": str(ckpt),
        "model": predictor.model_name,
        "source": source,
        "img_size": predictor.img_size,
        "conf_thres": predictor.conf_thres,
        "iou_thres": predictor.iou_thres,
        "device": str(predictor.device),
        "classes": predictor.classes,
        "slice": slicing.to_dict() if slicing is not None else None,
    }
    if slicing is not None:
        print(f"yoloz-detect: {describe(slicing)}")
    summary = run_detection(predictor, items, out_dir, options, extra)
    frames = f", {summary.frames} video frames" if summary.frames else ""
    print(f"{summary.images} images{frames}, {summary.boxes} detections -> {out_dir}")
    if summary.unreadable:
        first = summary.unreadable[0]
        more = f" and {len(summary.unreadable) - 1} more" if len(summary.unreadable) > 1 else ""
        raise SourceError(f"{len(summary.unreadable)} file(s) could not be read: {first}{more}")
    return summary


def _classes(value: Any) -> list[int] | None:
    """The ``classes`` option as a list of indices (``0`` or ``[0, 2]``; null keeps all).

    Raises:
        ConfigError: For anything but integers.
    """
    if value is None:
        return None
    values = list(value) if isinstance(value, ListConfig | list | tuple) else [value]
    if not values or not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
        raise ConfigError(f"classes must be class indices, e.g. [0, 2], got {value}")
    return [int(v) for v in values]


@report_errors
def _detect_task(cfg: DictConfig) -> None:
    detect(cfg)


def main() -> None:
    """Console entry point of ``yoloz-detect``."""
    quiet_expected_warnings()
    run_hydra(CONFIG_NAME, _detect_task, normalise_overrides(sys.argv[1:]))


if __name__ == "__main__":
    main()
