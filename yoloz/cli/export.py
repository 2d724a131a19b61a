"""``yoloz-export``: write a checkpoint or preset as ONNX, TorchScript, OpenVINO or TensorRT.

Usage::

    yoloz-export ckpt=runs/train/.../best.ckpt                 # ONNX beside the checkpoint
    yoloz-export ckpt=best.ckpt format=openvino
    yoloz-export ckpt=best.ckpt int8=true calib=data.yaml      # static int8 (ONNX Runtime)
    yoloz-export model=yoloz_s format=onnx dynamic=true        # untrained, for benchmarks

The work is `yoloz.export.export` (through `yoloz.tasks.export`); this module only hands it
``conf/export.yaml``.
"""

from __future__ import annotations

import sys

from omegaconf import DictConfig

from yoloz.cli.common import normalise_overrides, quiet_expected_warnings, report_errors
from yoloz.config import run_hydra
from yoloz.tasks.export import export_from_config

CONFIG_NAME = "export"


@report_errors
def _export_task(cfg: DictConfig) -> None:
    export_from_config(cfg)


def main() -> None:
    """Console entry point of ``yoloz-export``."""
    quiet_expected_warnings()
    run_hydra(CONFIG_NAME, _export_task, normalise_overrides(sys.argv[1:]))


if __name__ == "__main__":
    main()
