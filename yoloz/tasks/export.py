"""The export task: ``conf/export.yaml`` to `yoloz.export.export`, and what it prints."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from yoloz.export import FORMATS, ExportResult, export
from yoloz.plain import to_plain


def export_from_config(cfg: DictConfig) -> ExportResult:
    """Runs ``yoloz-export`` with a composed ``conf/export.yaml`` and prints where it wrote.

    The export goes to ``out``; without it, beside the checkpoint, or for a preset to
    ``paths.preset_dir`` (``runs/export/<date>_<time>``). The command makes no other folder.

    Raises:
        ConfigError: For a bad option, a missing runtime package or a failed self-check.
        CheckpointError: If ``ckpt`` is not a yoloz checkpoint.
    """
    out = cfg.out
    if out is None and cfg.ckpt is None:
        out = str(cfg.paths.preset_dir)
    img_size: Any = to_plain(cfg.img_size)
    result = export(
        ckpt=cfg.ckpt,
        model=to_plain(cfg.model) if cfg.get("model") is not None else None,
        format=str(cfg.format),
        img_size=img_size,
        batch=int(cfg.batch),
        dynamic=None if cfg.dynamic is None else bool(cfg.dynamic),
        half=bool(cfg.half),
        simplify=bool(cfg.simplify),
        nms=bool(cfg.nms),
        out=out,
        int8=bool(cfg.int8),
        calib=cfg.calib,
        calib_images=int(cfg.calib_images),
        device=str(cfg.device),
        check=bool(cfg.check),
        num_classes=None if cfg.num_classes is None else int(cfg.num_classes),
        overwrite=bool(cfg.overwrite),
        conf_thres=cfg.conf_thres,
        iou_thres=cfg.iou_thres,
        max_det=cfg.max_det,
    )
    print(summary_lines(result))
    return result


def summary_lines(result: ExportResult) -> str:
    """What was written, and the self-check's figures."""
    meta = result.metadata
    shape = "x".join("?" if s is None else str(s) for s in meta["input_shape"])
    lines = [
        f"exported {meta.get('model')} ({meta['format']}, {meta['precision']}, input {shape}) "
        f"-> {result.model_file}",
        f"metadata -> {result.metadata_file}",
    ]
    check = result.check
    if check:
        lines.append(
            f"self-check on {check['images']} images: max abs difference "
            f"{check['max_abs_diff']:.3g}, {check['measure']} "
            f"{check[check['measure']]:.3g} <= {check['tolerance']:g} (passed)"
        )
    if meta.get("nms"):
        lines.append(
            "the graph ends in NMS: [batch, max_det, 6] detections for a runtime of your own "
            f"(in Python: yoloz.export.load_runtime('{result.folder}', allow_nms=True))"
        )
        return "\n".join(lines)
    runtime = FORMATS[meta["format"]].backend
    lines.append(
        f"run it: yoloz-test backend={runtime} model_file={Path(result.folder)} | "
        f"yoloz-detect ckpt={Path(result.folder)} source=..."
    )
    return "\n".join(lines)
