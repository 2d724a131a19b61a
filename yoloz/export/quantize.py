"""Static int8 post-training quantisation: ONNX Runtime's for ONNX, NNCF's for OpenVINO.

`quantize_onnx`: QDQ format (QuantizeLinear/DequantizeLinear pairs around each quantised
operator, which ONNX Runtime fuses into integer kernels), int8 weights per output channel, uint8
activations calibrated by their min/max over the calibration images. The detect head's
convolutions and the decode after them stay in float: their outputs are box offsets and logits
whose 8-bit steps would move boxes by pixels. Without VNNI (AVX-512 or AVX2 without
``avx512_vnni``/``avx_vnni``), the weights use 7 bits (``reduce_range``), as ONNX Runtime
advises, to avoid the saturation of its u8s8 kernels there. `quantize_openvino`: OpenVINO's own
quantiser (NNCF) on the converted model, the same nodes kept in float.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torch import Tensor

from yoloz.errors import ConfigError
from yoloz.export.packages import require_package

#: Node name prefix of the detect head in graphs written by `yoloz.export.formats.write_onnx`.
HEAD_PREFIX = "/head/"


def cpu_has_vnni() -> bool:
    """Whether this CPU has VNNI int8 dot products (``avx512_vnni`` or ``avx_vnni``)."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_vnni" in flags or "avx_vnni" in flags


class _Images:
    """ONNX Runtime's calibration reader over a list of ``[1, 3, H, W]`` float inputs."""

    def __init__(self, input_name: str, images: Sequence[Tensor]) -> None:
        self.input_name = input_name
        self.images = iter(list(images))

    def get_next(self) -> dict[str, Any] | None:
        image = next(self.images, None)
        return None if image is None else {self.input_name: image.numpy()}

    def rewind(self) -> None:
        """Not needed: min/max calibration reads the images once."""


def float_nodes(model_path: Path) -> list[str]:
    """Names of the nodes that stay in float: the head's convs and every node fed by them.

    The graph's nodes are in topological order (ONNX requires it), so one pass finds every
    node downstream of a ``/head/`` node: the decode's sigmoid, grid and anchor arithmetic.
    """
    onnx = require_package("onnx", "onnxruntime")
    graph = onnx.load(str(model_path)).graph
    downstream: set[str] = set()
    names = []
    for node in graph.node:
        if node.name.startswith(HEAD_PREFIX) or any(i in downstream for i in node.input):
            names.append(node.name)
            downstream.update(node.output)
    return names


def quantize_onnx(source: Path, target: Path, images: Sequence[Tensor]) -> dict[str, Any]:
    """Quantises an fp32 ONNX file to int8 QDQ, calibrated on ``images``.

    Args:
        source: The fp32 ``model.onnx``.
        target: Where the int8 model goes (may equal ``source``).
        images: Calibration inputs, float ``[1, 3, H, W]`` in 0..1.

    Returns:
        What was done: ``images``, ``method``, ``reduce_range``, ``float_nodes``.

    Raises:
        ConfigError: If ONNX Runtime's quantisation tools are missing or there are no images.
    """
    require_package("onnxruntime", "onnxruntime")
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not images:
        raise ConfigError("int8 calibration needs at least one image")
    reduce_range = not cpu_has_vnni()
    excluded = float_nodes(source)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared),
            str(target),
            _Images("images", images),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            reduce_range=reduce_range,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            nodes_to_exclude=excluded,
        )
    return {
        "images": len(images),
        "method": "minmax",
        "format": "QDQ, per-channel int8 weights, uint8 activations",
        "reduce_range": reduce_range,
        "float_nodes": len(excluded),
    }


def quantize_openvino(onnx_path: Path, target: Path, images: Sequence[Tensor]) -> dict[str, Any]:
    """Quantises an fp32 ONNX export to an int8 OpenVINO IR with NNCF, calibrated on ``images``.

    OpenVINO's own post-training quantiser (NNCF, ``MIXED`` preset: symmetric int8 weights,
    asymmetric activations), with the same nodes kept in float as `quantize_onnx` (the detect
    head's convolutions and the decode). Running ONNX Runtime's QDQ graph in OpenVINO instead
    lost 1.5 (yolov5_n) to 17 (yoloz_n) points of mAP@0.5 on the CPU study's checkpoints; this
    path loses under 1 (README, Export and runtimes).

    Args:
        onnx_path: The fp32 ``model.onnx``.
        target: The ``model.xml`` to write (``model.bin`` beside it).
        images: Calibration inputs, float ``[1, 3, H, W]`` in 0..1.

    Returns:
        What was done: ``images``, ``method``, ``float_nodes``.

    Raises:
        ConfigError: If OpenVINO or NNCF is missing, or there are no images.
    """
    ov = require_package("openvino", "openvino")
    nncf = require_package("nncf", "openvino")
    if not images:
        raise ConfigError("int8 calibration needs at least one image")
    model = ov.convert_model(str(onnx_path))
    present = {op.get_friendly_name() for op in model.get_ops()}
    excluded = [name for name in float_nodes(onnx_path) if name in present]
    quantized = nncf.quantize(
        model,
        nncf.Dataset(list(images), lambda image: image.numpy()),
        preset=nncf.QuantizationPreset.MIXED,
        subset_size=len(images),
        ignored_scope=nncf.IgnoredScope(names=excluded, validate=False),
    )
    ov.save_model(quantized, str(target))
    return {
        "images": len(images),
        "method": "nncf post-training quantisation, mixed preset",
        "format": "OpenVINO IR with int8 FakeQuantize",
        "float_nodes": len(excluded),
    }
