"""``yoloz-export``: write a checkpoint or preset as ONNX, TorchScript, OpenVINO, TensorRT, ...

The formats are the rows of `yoloz.export.formats.FORMATS`, a plugin's included
(``plugins=[mylab.fmt] format=myformat``).

Usage::

    yoloz-export ckpt=runs/train/.../best.ckpt                 # ONNX beside the checkpoint
    yoloz-export ckpt=best.ckpt format=openvino
    yoloz-export ckpt=best.ckpt int8=true calib=data.yaml      # static int8 (ONNX Runtime)
    yoloz-export model=yoloz_s format=onnx dynamic=true        # untrained, for benchmarks

The work is `yoloz.export.export` (through `yoloz.tasks.export`); this module only hands it
``conf/export.yaml``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from yoloz.cli.common import quiet_expected_warnings, report_errors, run_command_line

if TYPE_CHECKING:
    from omegaconf import DictConfig

CONFIG_NAME = "export"


@report_errors
def _export_task(cfg: DictConfig) -> None:
    quiet_expected_warnings()
    from yoloz.tasks.export import export_from_config

    export_from_config(cfg)


def main() -> None:
    """Console entry point of ``yoloz-export``."""
    run_command_line("yoloz-export", CONFIG_NAME, __doc__, _export_task)


if __name__ == "__main__":
    main()
