"""Writers of the export formats, one signature for all: ``writer(request) -> record | None``.

Each writer takes a `~yoloz.export.formats.WriteRequest` (the fused eval-mode detector, an
example input of the export shape, the target file and the options) and writes the model file;
with int8 it runs the row's quantiser (``request.quantize``) and returns the calibration's
record. `yoloz.export.export` finds the writer on the format's row, writes ``metadata.yaml``
and runs the self-check. The ONNX-based writers share `write_onnx_graph`.

- ONNX: ``torch.onnx.export`` with the TorchScript-based exporter (``dynamo=False``), opset 17.
  It exports the detector (decode included) in about a second and keeps batch, height and
  width symbolic with ``dynamic=true``; the ``torch.export`` exporter took about a minute on
  the same model and produced a graph whose decode broadcast failed at a second input shape.
  ``simplify=true`` runs onnxslim on the result; int8 quantises the file in place.
- TorchScript: ``torch.jit.trace`` (the decoded output; shapes stay symbolic in the trace).
- OpenVINO: ``openvino.convert_model`` of the intermediate ONNX file, saved as IR
  (``model.xml`` + ``model.bin``; ``half`` stores fp16 weights, which the CPU plugin runs in
  fp32 unless it has native fp16); int8 quantises that ONNX file into the IR instead.
- TensorRT: an engine built from the intermediate ONNX file by TensorRT's builder on a CUDA
  device (``half``: fp16 kernels allowed; ``dynamic``: one optimisation profile up to the
  export shape).
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from yoloz.errors import ConfigError
from yoloz.export.formats import WriteRequest
from yoloz.export.packages import require_package

#: ONNX opset of the exported graphs.
ONNX_OPSET = 17
#: Graph input and output names.
INPUT_NAME, OUTPUT_NAME = "images", "output0"


def write_onnx_graph(
    model: nn.Module,
    example: Tensor,
    path: Path,
    dynamic: bool,
    simplify: bool = False,
    opset: int = ONNX_OPSET,
) -> Path:
    """Exports ``model`` to an ONNX file at ``path``.

    Args:
        model: Fused eval-mode detector mapping ``[B, 3, H, W]`` to ``[B, N, 5 + nc]``.
        example: An input of the export shape and dtype.
        path: Target ``.onnx`` file.
        dynamic: Batch, height and width symbolic.
        simplify: Run onnxslim on the exported graph.
        opset: ONNX opset.

    Returns:
        ``path``.
    """
    onnx = require_package("onnx", "onnxruntime")
    axes = (
        {INPUT_NAME: {0: "batch", 2: "height", 3: "width"}, OUTPUT_NAME: {0: "batch", 1: "boxes"}}
        if dynamic
        else None
    )
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer and deprecation notices of the exporter
        torch.onnx.export(
            model,
            (example,),
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes=axes,
            do_constant_folding=True,
        )
    graph = onnx.load(str(path))
    onnx.checker.check_model(graph)
    if simplify:
        slim = require_package("onnxslim", "onnxruntime")
        graph = slim.slim(graph)
        onnx.save(graph, str(path))
    return path


def _intermediate_onnx(request: WriteRequest) -> Path:
    """Writes the intermediate ONNX file of a format written through ONNX; returns its path."""
    if request.onnx_path is None:
        raise ConfigError(f"format={request.format.name}: no intermediate ONNX path was given")
    return write_onnx_graph(
        request.model,
        request.example,
        request.onnx_path,
        request.dynamic,
        simplify=request.simplify,
    )


def write_onnx(request: WriteRequest) -> dict[str, Any] | None:
    """Writes ``model.onnx``; with int8, quantises it in place (ONNX Runtime's QDQ).

    Returns:
        The int8 calibration's record, or None.
    """
    path = write_onnx_graph(
        request.model,
        request.example,
        request.path,
        request.dynamic,
        simplify=request.simplify,
    )
    return request.quantize(path, path) if request.int8 else None


def write_torchscript(request: WriteRequest) -> None:
    """Traces the model on the example input and saves the TorchScript module."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer warnings about shape-dependent Python values
        traced = torch.jit.trace(request.model, request.example, strict=False, check_trace=False)
    traced.save(str(request.path))


def write_openvino(request: WriteRequest) -> dict[str, Any] | None:
    """Converts the intermediate ONNX file to OpenVINO IR (``model.xml`` + ``model.bin``).

    With int8, OpenVINO's quantiser (NNCF) writes the IR from the ONNX file instead.

    Returns:
        The int8 calibration's record, or None.
    """
    onnx_path = _intermediate_onnx(request)
    if request.int8:
        return request.quantize(onnx_path, request.path)
    ov = require_package("openvino", request.format.backend)
    converted = ov.convert_model(str(onnx_path))
    ov.save_model(converted, str(request.path), compress_to_fp16=bool(request.half))
    return None


def write_tensorrt(request: WriteRequest, workspace_gib: int = 4) -> None:
    """Builds a TensorRT engine from the intermediate ONNX file (CUDA device and TensorRT).

    Raises:
        ConfigError: Without CUDA or TensorRT, or if TensorRT cannot parse the graph.
    """
    if not torch.cuda.is_available():
        raise ConfigError("format=tensorrt needs a CUDA device; this machine has none")
    trt = require_package("tensorrt", request.format.backend)
    onnx_path = _intermediate_onnx(request)
    logger = trt.Logger(trt.Logger.WARNING)
    builder = trt.Builder(logger)
    network = builder.create_network(0)
    parser = trt.OnnxParser(network, logger)
    if not parser.parse(onnx_path.read_bytes()):
        errors = "; ".join(str(parser.get_error(i)) for i in range(parser.num_errors))
        raise ConfigError(f"{onnx_path}: TensorRT cannot parse it ({errors})")
    config = builder.create_builder_config()
    config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, workspace_gib << 30)
    if request.half:
        config.set_flag(trt.BuilderFlag.FP16)
    if request.dynamic:
        shape = tuple(request.example.shape)
        profile = builder.create_optimization_profile()
        smallest = (1, 3, 32, 32)
        profile.set_shape(INPUT_NAME, smallest, shape, shape)
        config.add_optimization_profile(profile)
    engine = builder.build_serialized_network(network, config)
    if engine is None:
        raise ConfigError(f"{onnx_path}: TensorRT could not build an engine")
    request.path.write_bytes(bytes(engine))
