"""The detect task: a `~yoloz.inference.Predictor` over files and the outputs it writes.

`run_detection` writes annotated images and videos, YOLO label files, class crops and
``detections.json``; `detect` turns a composed ``conf/detect.yaml`` into its arguments (what
``yoloz-detect`` runs).
"""

from __future__ import annotations

import json
import os
import sys
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from omegaconf import DictConfig
from torch import Tensor
from tqdm import tqdm

from yoloz.config import required
from yoloz.detections import Detections
from yoloz.errors import ConfigError
from yoloz.inference import Predictor
from yoloz.plain import to_plain
from yoloz.settings import DETECT, NMSSettings, slice_options
from yoloz.slicing import describe
from yoloz.sources import SourceError, SourceItem, list_sources, read_image_bgr, video_frames
from yoloz.viz import class_colors, draw_detections

#: YOLOv5's crop margins (``save_one_box``): the box grows by this factor and these pixels.
CROP_GAIN, CROP_PAD = 1.02, 10


def yolo_label_lines(
    detections: Detections | Tensor, shape: Sequence[int], conf: bool = True
) -> list[str]:
    """YOLO-format rows ``class cx cy w h [confidence]`` normalised to an image of ``(h, w)``.

    Without ``conf`` the rows have the 5 columns of a label file
    (`yoloz.data.formats.yolo` reads them back as labels).

    Args:
        detections: `Detections`, or ``[n, 6]`` (x1, y1, x2, y2, confidence, class) pixels.
        shape: (h, w, ...) of the image.
        conf: Append the confidence as a 6th column (YOLOv5's ``save_conf``).
    """
    rows = detections.to_tensor() if isinstance(detections, Detections) else detections
    h, w = float(shape[0]), float(shape[1])
    lines = []
    for x1, y1, x2, y2, score, cls in rows.tolist():
        cx, cy = (x1 + x2) / 2 / w, (y1 + y2) / 2 / h
        bw, bh = (x2 - x1) / w, (y2 - y1) / h
        row = f"{int(cls)} {cx:.6f} {cy:.6f} {bw:.6f} {bh:.6f}"
        lines.append(f"{row} {score:.5f}" if conf else row)
    return lines


@dataclass
class DetectOptions:
    """What `run_detection` writes and how it draws (YOLOv5's ``detect.py`` options).

    Attributes:
        save_images: Annotated images and videos.
        save_txt: ``labels/<name>.txt`` YOLO rows (5 columns, readable as labels).
        save_conf: Add the confidence as a 6th column to those rows.
        save_json: ``detections.json``.
        save_crop: ``crops/<class>/<name>.jpg``: each box cut from the original image (grown
            by 2 % and 10 px, as YOLOv5 does).
        show_labels: Write class names on the boxes (YOLOv5's ``hide_labels`` inverted).
        show_conf: Append the confidence to them (``hide_conf`` inverted).
        line_width: Box line width in pixels (None scales it with the image).
    """

    save_images: bool = True
    save_txt: bool = True
    save_conf: bool = False
    save_json: bool = True
    save_crop: bool = False
    show_labels: bool = True
    show_conf: bool = True
    line_width: int | None = None


@dataclass
class DetectSummary:
    """What a detection run did."""

    images: int = 0
    frames: int = 0
    boxes: int = 0
    unreadable: list[str] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)


class _DetectionWriter:
    """Accumulates the outputs of one detection run (annotated files, labels, JSON records)."""

    def __init__(self, out_dir: Path, predictor: Predictor, options: DetectOptions) -> None:
        self.out_dir = out_dir
        self.predictor = predictor
        self.class_names = list(predictor.class_names)
        self.colors = class_colors(self.class_names)
        self.options = options
        self.summary = DetectSummary()
        self.records: list[dict[str, Any]] = []

    def annotate(self, img: np.ndarray, det: Detections) -> np.ndarray:
        """Returns BGR ``img`` with ``det`` drawn (uint8 BGR)."""
        return draw_detections(
            img,
            det,
            self.class_names,
            self.colors,
            show_labels=self.options.show_labels,
            show_conf=self.options.show_conf,
            line_width=self.options.line_width,
            bgr=True,
        )

    def add(
        self, path: Path, frame: int | None, stem: str, det: Detections, img: np.ndarray
    ) -> None:
        """Records one image's (or frame's) detections, writes its label file and crops."""
        self.summary.boxes += len(det)
        if self.options.save_txt:
            label = self.out_dir / "labels" / f"{stem}.txt"
            label.parent.mkdir(parents=True, exist_ok=True)
            lines = yolo_label_lines(det, det.orig_shape, conf=self.options.save_conf)
            label.write_text("\n".join(lines) + ("\n" if lines else ""))
            self.summary.outputs.append(label)
        if self.options.save_crop:
            self.crops(img, stem, det)
        record = det.to_dict()
        del record["path"]  # the source file, also for a video frame
        self.records.append({"path": str(path), "file": path.name, "frame": frame, **record})

    def crops(self, img: np.ndarray, stem: str, det: Detections) -> None:
        """Writes each box of ``det`` cut from BGR ``img`` as ``crops/<class>/<stem>[_k].jpg``."""
        height, width = img.shape[:2]
        count: dict[str, int] = defaultdict(int)
        for (x1, y1, x2, y2), name in zip(det.boxes.tolist(), det.names, strict=True):
            cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
            half_w = ((x2 - x1) * CROP_GAIN + CROP_PAD) / 2
            half_h = ((y2 - y1) * CROP_GAIN + CROP_PAD) / 2
            left, right = max(int(cx - half_w), 0), min(int(cx + half_w), width)
            top, bottom = max(int(cy - half_h), 0), min(int(cy + half_h), height)
            if right <= left or bottom <= top:
                continue
            folder = self.out_dir / "crops" / _safe_name(name)
            folder.mkdir(parents=True, exist_ok=True)
            index = count[name]
            count[name] += 1
            target = folder / (f"{stem}.jpg" if index == 0 else f"{stem}_{index + 1}.jpg")
            if not cv2.imwrite(str(target), img[top:bottom, left:right]):
                raise SourceError(f"{target}: cannot be written")
            self.summary.outputs.append(target)

    def image(self, item: SourceItem) -> None:
        """Detects in one image file and writes its outputs."""
        img = read_image_bgr(item.path)
        det = self.predictor(img, bgr=True)
        self.summary.images += 1
        if self.options.save_images:
            target = self.out_dir / f"{item.stem}{item.path.suffix.lower()}"
            if not cv2.imwrite(str(target), self.annotate(img, det)):
                raise SourceError(f"{target}: cannot be written")
            self.summary.outputs.append(target)
        self.add(item.path, None, item.stem, det, img)

    def video(self, item: SourceItem) -> None:
        """Detects in every frame of a video and writes the annotated video and labels."""
        frames, count, fps, size = video_frames(item.path)
        writer = None
        if self.options.save_images:
            target = self.out_dir / f"{item.stem}.mp4"
            writer = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
            if not writer.isOpened():
                raise SourceError(f"{target}: cannot open a video writer")
            self.summary.outputs.append(target)
        bar = tqdm(
            total=count or None,
            desc=item.path.name[-30:],
            unit="frame",
            leave=False,
            file=sys.stderr,
        )
        try:
            for index, frame in enumerate(frames):
                det = self.predictor(frame, bgr=True)
                self.summary.frames += 1
                if writer is not None:
                    writer.write(self.annotate(frame, det))
                self.add(item.path, index, f"{item.stem}_{index}", det, frame)
                bar.update(1)
        finally:
            bar.close()
            if writer is not None:
                writer.release()

    def write_json(self, extra: Mapping[str, Any] | None) -> None:
        """Writes ``detections.json``: ``extra`` fields, class names and every record."""
        path = self.out_dir / "detections.json"
        document = {**(extra or {}), "class_names": self.class_names, "images": self.records}
        path.write_text(json.dumps(document, indent=1))
        self.summary.outputs.append(path)


def _safe_name(name: str) -> str:
    """A class name usable as a folder name (path separators replaced)."""
    cleaned = "".join("_" if ch in "/\\:" else ch for ch in str(name)).strip(". ")
    return cleaned or "unnamed"


def run_detection(
    predictor: Predictor,
    items: Sequence[SourceItem],
    out_dir: str | os.PathLike,
    options: DetectOptions | None = None,
    extra_json: Mapping[str, Any] | None = None,
) -> DetectSummary:
    """Runs ``predictor`` over every image and video frame and writes the outputs.

    Writes into ``out_dir``: each image annotated under its own name, each video annotated as
    ``<name>.mp4``, ``labels/<name>.txt`` per image or frame (YOLO rows normalised to the
    original image, with a confidence column under ``save_conf``), ``crops/<class>/`` under
    ``save_crop`` and ``detections.json`` (file names and boxes in original pixels).
    Unreadable files are skipped with a warning (and listed in the summary) so one bad file
    does not stop a folder; the caller decides how to exit.

    Args:
        predictor: The model wrapper (its class names label the outputs).
        items: Files from :func:`list_sources`.
        out_dir: Output folder (created).
        options: What to write.
        extra_json: Extra top-level fields of ``detections.json`` (model, thresholds...).

    Returns:
        Counts, unreadable files and written paths.
    """
    options = options or DetectOptions()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    writer = _DetectionWriter(out, predictor, options)
    progress = tqdm(
        total=len(items), desc="detect", unit="file", dynamic_ncols=True, file=sys.stderr
    )
    for item in items:
        progress.set_postfix_str(item.path.name[-40:])
        try:
            (writer.video if item.is_video else writer.image)(item)
        except SourceError as exc:
            writer.summary.unreadable.append(str(item.path))
            tqdm.write(f"warning: {exc}", file=sys.stderr)
        progress.update(1)
    progress.close()
    if options.save_json:
        writer.write_json(extra_json)
    return writer.summary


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
    nms = detection_settings(cfg)
    items = list_sources(source)
    slicing = slice_options(cfg.get("slice"))
    predictor = Predictor.from_checkpoint(
        ckpt,
        device=cfg.device,
        half=bool(cfg.half),
        img_size=int(cfg.img_size) if cfg.img_size else None,
        nms=nms,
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
    if nms.classes is not None:
        unknown = sorted(set(nms.classes) - set(range(len(predictor.class_names))))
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
        "conf_thres": nms.conf_thres,
        "iou_thres": nms.iou_thres,
        "device": str(predictor.device),
        "classes": None if nms.classes is None else list(nms.classes),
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


def detection_settings(cfg: DictConfig) -> NMSSettings:
    """The NMS of ``yoloz-detect``: `yoloz.settings.DETECT` with the command's values.

    Raises:
        ConfigError: For a threshold outside [0, 1], a bad ``max_det`` or class list.
    """
    values = {
        "conf_thres": cfg.conf_thres,
        "iou_thres": cfg.iou_thres,
        "max_det": cfg.max_det,
        "agnostic": cfg.agnostic_nms,
        "classes": to_plain(cfg.get("classes")),
    }
    return NMSSettings.from_mapping(values, DETECT)
