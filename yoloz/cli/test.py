"""``yoloz-test``: evaluate a checkpoint on a dataset's test split.

Usage::

    yoloz-test ckpt=runs/train/<run>/best.ckpt               # the run's own dataset
    yoloz-test ckpt=best.ckpt data=path/to/data.yaml trainer=gpu
    yoloz-test ckpt=best.ckpt data=synthetic_cones class_subset=[yellow,blue]

Prints the results table (mAP@0.5 overall and by size, mAP@.5:.95, per class and for the
class subset) and the batch-1 latency, and writes into ``runs/test/<date>_<time>``:

- ``results.json``: model name, parameters, GFLOPs, image size, device, every metric, the
  latency figures, the resolved config and the per-class table (see
  `yoloz.tasks.test.run_test`);
- ``predictions.json``: every detection in COCO results format (``image_id`` is the image's
  index in the split, ``category_id`` the class index, ``bbox`` [x, y, w, h] in original
  pixels);
- ``metrics.csv``: one row for all classes, one for the subset, one per class;
- ``pr_curves.png``, ``map50_by_size.png``, ``confusion_matrix.png``.

Without ``data=...`` the dataset is the one the checkpoint was trained on, read from the
``config.yaml`` that ``yoloz-train`` writes next to its checkpoints. The task itself is
`yoloz.tasks.test.evaluate`, or `yoloz.tasks.sliced_test.evaluate_sliced` with ``slice=true``:
this command chooses.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from yoloz.cli.common import quiet_expected_warnings, report_errors, run_command_line
from yoloz.config import required

if TYPE_CHECKING:
    from omegaconf import DictConfig

CONFIG_NAME = "test"
USAGE = "yoloz-test ckpt=PATH [data=...]"


@report_errors
def _test_task(cfg: DictConfig) -> None:
    quiet_expected_warnings()
    if cfg.get("model_file") is None and (cfg.get("backend") or "torch") == "torch":
        required(cfg, "ckpt", USAGE)  # before PyTorch and Lightning load
    from yoloz.settings import slice_options
    from yoloz.tasks.sliced_test import evaluate_sliced
    from yoloz.tasks.test import evaluate

    sliced = slice_options(cfg.get("slice")) is not None
    (evaluate_sliced if sliced else evaluate)(cfg)


def main() -> None:
    """Console entry point of ``yoloz-test``."""
    run_command_line("yoloz-test", CONFIG_NAME, __doc__, _test_task)


if __name__ == "__main__":
    main()
