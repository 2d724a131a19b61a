"""``yoloz-detect``: run a trained checkpoint on images, folders or videos.

Usage::

    yoloz-detect ckpt=runs/train/.../best.ckpt source=street.jpg
    yoloz-detect ckpt=best.ckpt source=frames/ conf_thres=0.4 out_dir=detections/
    yoloz-detect ckpt=best.ckpt source=lap.mp4 trainer=gpu

Writes into ``out_dir`` (default ``runs/detect/<time>``): each image annotated with boxes in
class colours (cones in their own colours, other datasets a fixed palette) under its own file
name, each video annotated as ``<name>.mp4``, one YOLO-format ``labels/<name>.txt`` per image
or video frame (``class cx cy w h confidence``, normalised to the original image) and
``detections.json`` with every box in original-image pixels.

The work is `yoloz.inference`'s (`Predictor`, `list_sources`, `run_detection`); this module
only turns ``conf/detect.yaml`` into their arguments.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from yoloz.cli.common import quiet_expected_warnings, report_errors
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
    predictor = Predictor.from_checkpoint(
        ckpt,
        device=cfg.device,
        half=bool(cfg.half),
        img_size=int(cfg.img_size) if cfg.img_size else None,
        conf_thres=float(cfg.conf_thres),
        iou_thres=float(cfg.iou_thres),
        max_det=int(cfg.max_det),
        agnostic=bool(cfg.agnostic_nms),
    )
    options = DetectOptions(
        save_images=bool(cfg.save_images),
        save_txt=bool(cfg.save_txt),
        save_json=bool(cfg.save_json),
        show_labels=bool(cfg.show_labels),
        show_conf=bool(cfg.show_conf),
        line_width=int(cfg.line_width) if cfg.line_width else None,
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
    }
    summary = run_detection(predictor, items, out_dir, options, extra)
    frames = f", {summary.frames} video frames" if summary.frames else ""
    print(f"{summary.images} images{frames}, {summary.boxes} detections -> {out_dir}")
    if summary.unreadable:
        first = summary.unreadable[0]
        more = f" and {len(summary.unreadable) - 1} more" if len(summary.unreadable) > 1 else ""
        raise SourceError(f"{len(summary.unreadable)} file(s) could not be read: {first}{more}")
    return summary


@report_errors
def _detect_task(cfg: DictConfig) -> None:
    detect(cfg)


def main() -> None:
    """Console entry point of ``yoloz-detect``."""
    quiet_expected_warnings()
    run_hydra(CONFIG_NAME, _detect_task)
