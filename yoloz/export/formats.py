"""The export formats and runtime backends: one table each, read by everything that names them.

`FORMATS` says, per format, the model file an export folder holds, the backend that runs it by
default, the options it takes and the packages it uses; `BACKENDS` says, per runtime backend,
the formats it runs, the package it imports and the pip extra that installs it. The exporter
(`yoloz.export.exporter`), the metadata checks, the runtimes (`yoloz.export.runtime`), the
export task's hints, the Predictor's path test and the latency benchmark read these tables, so
a new format is a row here, a writer (`yoloz.export.writers`) and a runtime class.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Format:
    """One export format.

    Attributes:
        name: The ``format=`` value.
        model_file: The model file's name in the export folder.
        backend: The runtime backend that runs it when none is named.
        int8: Static int8 quantisation is offered (``int8=true``).
        half_needs_cuda: fp16 (``half=true``) is traced on a CUDA device.
        packages: Python packages whose versions the metadata records.
    """

    name: str
    model_file: str
    backend: str
    int8: bool
    half_needs_cuda: bool
    packages: tuple[str, ...]


@dataclass(frozen=True)
class Backend:
    """One runtime backend.

    Attributes:
        name: The ``backend=`` value.
        formats: The formats it runs, its own first.
        package: The module it imports.
        extra: The pip extra of yoloz that installs that module (empty: not on PyPI's extras).
    """

    name: str
    formats: tuple[str, ...]
    package: str
    extra: str


FORMATS: dict[str, Format] = {
    f.name: f
    for f in (
        Format("onnx", "model.onnx", "onnxruntime", True, True, ("onnx", "onnxruntime")),
        Format("torchscript", "model.torchscript", "torchscript", False, True, ()),
        Format("openvino", "model.xml", "openvino", True, False, ("onnx", "openvino")),
        Format("tensorrt", "model.engine", "tensorrt", False, True, ("tensorrt",)),
    )
}
BACKENDS: dict[str, Backend] = {
    b.name: b
    for b in (
        Backend("onnxruntime", ("onnx",), "onnxruntime", "onnx"),
        Backend("openvino", ("openvino", "onnx"), "openvino", "openvino"),
        Backend("torchscript", ("torchscript",), "torch", ""),
        Backend("tensorrt", ("tensorrt",), "tensorrt", ""),
    )
}
#: Every ``backend=`` value of the commands: PyTorch (a checkpoint) or a runtime of an export.
ALL_BACKENDS: tuple[str, ...] = ("torch", *BACKENDS)
#: The model files' suffixes, by which a path is recognised as an export.
MODEL_SUFFIXES: frozenset[str] = frozenset(
    "." + f.model_file.rsplit(".", 1)[1] for f in FORMATS.values()
)
