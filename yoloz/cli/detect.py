"""``yoloz-detect``: run a trained checkpoint on images, folders or videos.

Usage::

    yoloz-detect ckpt=runs/train/.../best.ckpt source=street.jpg
    yoloz-detect ckpt=best.ckpt source=frames/ conf_thres=0.4 out_dir=detections/
    yoloz-detect ckpt=best.ckpt source=lap.mp4 device=cuda half=true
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

The work is `yoloz.tasks.detect.detect`'s (a `~yoloz.inference.Predictor` over the files of
`yoloz.sources.list_sources`, outputs by `~yoloz.tasks.detect.run_detection`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from yoloz.cli.common import quiet_expected_warnings, report_errors, run_command_line
from yoloz.config import required

if TYPE_CHECKING:
    from omegaconf import DictConfig

CONFIG_NAME = "detect"
USAGE = "yoloz-detect ckpt=PATH source=IMAGE|FOLDER|VIDEO"


@report_errors
def _detect_task(cfg: DictConfig) -> None:
    quiet_expected_warnings()
    for key in ("ckpt", "source"):
        required(cfg, key, USAGE)  # before PyTorch loads
    from yoloz.tasks.detect import detect

    detect(cfg)


def main() -> None:
    """Console entry point of ``yoloz-detect``."""
    run_command_line("yoloz-detect", CONFIG_NAME, __doc__, _detect_task)


if __name__ == "__main__":
    main()
