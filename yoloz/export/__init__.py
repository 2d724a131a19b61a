"""Export and runtimes: the detector in ONNX, TorchScript, OpenVINO or TensorRT, and back.

The face of the subpackage::

    from yoloz.export import export, load_runtime

    result = export(ckpt="runs/train/run/best.ckpt", format="onnx")   # folder + metadata.yaml
    model = load_runtime(result.folder)      # decoded [B, N, 5 + nc], as the eager detector

Inside, one file per concern: `formats` (the tables of formats and backends), `writers` (one
writer per format), `exporter` (`export`: options, model, folder, metadata), `checking`
(calibration and self-check images, `self_check`), `quantize` (static int8), `nms` (in-graph
NMS), `metadata` (``metadata.yaml``), `packages` (optional runtime packages) and `runtime`
(`RuntimeModel` per backend, `load_runtime`, `RuntimeModule` for ``yoloz-test``).
"""

from yoloz.export.checking import calibration_images, check_images, nms_disagreement, self_check
from yoloz.export.exporter import ExportResult, export
from yoloz.export.formats import ALL_BACKENDS, BACKENDS, FORMATS
from yoloz.export.runtime import RuntimeModel, RuntimeModule, is_runtime, load_runtime

__all__ = [
    "ALL_BACKENDS",
    "BACKENDS",
    "FORMATS",
    "ExportResult",
    "RuntimeModel",
    "RuntimeModule",
    "calibration_images",
    "check_images",
    "export",
    "is_runtime",
    "load_runtime",
    "nms_disagreement",
    "self_check",
]
