"""Export and runtimes: the detector in ONNX, TorchScript, OpenVINO, TensorRT or a plugin's format.

The face of the subpackage::

    from yoloz.export import export, load_runtime

    result = export(ckpt="runs/train/run/best.ckpt", format="onnx")   # folder + metadata.yaml
    model = load_runtime(result.folder)      # decoded [B, N, 5 + nc], as the eager detector

Inside, one file per concern: `formats` (the tables of formats and backends, a row per name
with its writer, runtime class and rules; `register_format` and `register_backend` for
plugins), `writers` (one writer per format, one signature: `WriteRequest`), `exporter`
(`export`: options, model, folder, metadata), `checking` (calibration and self-check images,
`self_check`), `quantize` (static int8), `nms` (in-graph NMS), `metadata` (``metadata.yaml``),
`packages` (optional runtime packages) and `runtime` (`RuntimeModel`, the base of every
backend's class; `load_runtime`, `RuntimeModule` for ``yoloz-test``).

A plugin's format is one module that registers a `Format` and a `Backend` row (see
``docs/architecture.md``, "Adding an export format")::

    from yoloz.export import Backend, Format, register_backend, register_format
"""

from yoloz.export.checking import calibration_images, check_images, nms_disagreement, self_check
from yoloz.export.exporter import ExportResult, export
from yoloz.export.formats import (
    BACKENDS,
    FORMATS,
    Backend,
    Format,
    WriteRequest,
    all_backends,
    register_backend,
    register_format,
)
from yoloz.export.runtime import RuntimeModel, RuntimeModule, is_runtime, load_runtime

__all__ = [
    "BACKENDS",
    "FORMATS",
    "Backend",
    "ExportResult",
    "Format",
    "RuntimeModel",
    "RuntimeModule",
    "WriteRequest",
    "all_backends",
    "calibration_images",
    "check_images",
    "export",
    "is_runtime",
    "load_runtime",
    "nms_disagreement",
    "register_backend",
    "register_format",
    "self_check",
]
