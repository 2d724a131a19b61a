"""Writers of each export format from a fused eval-mode detector.

Each writer takes the model, an example input of the export shape and the target file, and
writes the model; `yoloz.export.export` chooses the writer, writes ``metadata.yaml`` and runs
the self-check.

- ONNX: ``torch.onnx.export`` with the TorchScript-based exporter (``dynamo=False``), opset 17.
  It exports the detector (decode included) in about a second and keeps batch, height and
  width symbolic with ``dynamic=true``; the ``torch.export`` exporter took about a minute on
  the same model and produced a graph whose decode broadcast failed at a second input shape.
  ``simplify=true`` runs onnxslim on the result.
- TorchScript: ``torch.jit.trace`` (the decoded output; shapes stay symbolic in the trace).
- OpenVINO: ``openvino.convert_model`` of the ONNX file, saved as IR (``model.xml`` +
  ``model.bin``; ``half`` stores fp16 weights, which the CPU plugin runs in fp32 unless it has
  native fp16).
- TensorRT: an engine built from the ONNX file by TensorRT's builder on a CUDA device
  (``half``: fp16 kernels allowed; ``dynamic``: one optimisation profile up to the export
  shape).
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from yoloz.errors import ConfigError
from yoloz.export.packages import require_package

#: ONNX opset of the exported graphs.
ONNX_OPSET = 17
#: Graph input and output names.
INPUT_NAME, OUTPUT_NAME = "images", "output0"


def write_onnx(
    model: nn.Module,
    example: Tensor,
    path: Path,
    dynamic: bool,
    simplify: bool = False,
    opset: int = ONNX_OPSET,
) -> Path:
    """Exports ``model`` to ONNX at ``path``.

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


def write_torchscript(model: nn.Module, example: Tensor, path: Path) -> Path:
    """Traces ``model`` on ``example`` and saves the TorchScript module at ``path``."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # tracer warnings about shape-dependent Python values
        traced = torch.jit.trace(model, example, strict=False, check_trace=False)
    traced.save(str(path))
    return path


def write_openvino(onnx_path: Path, path: Path, half: bool) -> Path:
    """Converts an ONNX file to OpenVINO IR (``path`` = ``model.xml``, beside it ``model.bin``)."""
    ov = require_package("openvino", "openvino")
    converted = ov.convert_model(str(onnx_path))
    ov.save_model(converted, str(path), compress_to_fp16=bool(half))
    return path


def write_tensorrt(
    onnx_path: Path, path: Path, example: Tensor, dynamic: bool, half: bool, workspace_gib: int = 4
) -> Path:
    """Builds a TensorRT engine from an ONNX file (CUDA device and TensorRT required).

    Raises:
        ConfigError: Without CUDA or TensorRT, or if TensorRT cannot parse the graph.
    """
    if not torch.cuda.is_available():
        raise ConfigError("format=tensorrt needs a CUDA device; this machine has none")
    trt = require_package("tensorrt", "tensorrt")
    logger = trt.Logger(trt.Logger.WARNING)
    builder = trt.Builder(logger)
    network = builder.create_network(0)
    parser = trt.OnnxParser(network, logger)
    if not parser.parse(onnx_path.read_bytes()):
        errors = "; ".join(str(parser.get_error(i)) for i in range(parser.num_errors))
        raise ConfigError(f"{onnx_path}: TensorRT cannot parse it ({errors})")
    config = builder.create_builder_config()
    config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, workspace_gib << 30)
    if half:
        config.set_flag(trt.BuilderFlag.FP16)
    if dynamic:
        shape = tuple(example.shape)
        profile = builder.create_optimization_profile()
        smallest = (1, 3, 32, 32)
        profile.set_shape(INPUT_NAME, smallest, shape, shape)
        config.add_optimization_profile(profile)
    engine = builder.build_serialized_network(network, config)
    if engine is None:
        raise ConfigError(f"{onnx_path}: TensorRT could not build an engine")
    path.write_bytes(bytes(engine))
    return path


def remove_file(path: Path) -> None:
    """Deletes an intermediate file or folder of an export, if present."""
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()
