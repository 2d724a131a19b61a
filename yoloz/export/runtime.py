"""Exported models as callables: ONNX Runtime, OpenVINO, TorchScript and TensorRT (and plugins').

`load_runtime` opens what ``yoloz-export`` wrote (a folder with the model file and its
``metadata.yaml``) and returns a `RuntimeModel`, which maps float ``[B, 3, H, W]`` images in
0..1 to the decoded ``[B, N, 5 + nc]`` of the eager `~yoloz.models.detector.Detector`, so
`yoloz.Predictor`, ``yoloz-test``, ``yoloz-detect`` and the latency callback take it where
they take the PyTorch model::

    from yoloz.export.runtime import load_runtime

    model = load_runtime("runs/export/best_onnx", backend="onnxruntime")
    decoded = model(images)          # [B, N, 5 + nc] on the images' device

A model exported with a fixed input shape takes any smaller input: it is padded at the bottom
and right with the letterbox grey (114), which leaves box coordinates unchanged, and a batch
larger than the exported one is run in chunks. The runtime packages are optional extras
(``pip install yoloz[onnx]``, ``yoloz[openvino]``; TensorRT comes with NVIDIA's wheels), and
a missing one is a one-line error naming the extra.

Each backend's row of `yoloz.export.formats.BACKENDS` names its runtime class, a subclass of
`RuntimeModel` (a plugin's backend subclasses it too: `_open` and `forward`); `load_runtime`
finds the class through that row.
"""

from __future__ import annotations

import abc
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import Tensor

from yoloz.errors import ConfigError
from yoloz.export.formats import BACKENDS
from yoloz.export.metadata import choose_backend, read_metadata
from yoloz.export.packages import require_package
from yoloz.loading import resolve_device
from yoloz.models import check_img_size
from yoloz.ops import evaluation_outputs
from yoloz.settings import NMSSettings

#: Letterbox fill of the data pipeline, as a fraction of 255.
PAD_VALUE = 114 / 255.0


class RuntimeModel(abc.ABC):
    """An exported detector behind one call: float images in, decoded predictions out.

    Subclasses run one format (`_open` the file, `forward` one input); this class handles what
    every backend shares: input checks, padding to a fixed exported shape, chunking to a fixed
    batch, dtype and device.

    Attributes:
        backend: The backend name (``onnxruntime``, ``openvino``, ...).
        path: The model file.
        metadata: The export's ``metadata.yaml``.
        device: Where outputs are returned (and, for GPU backends, where it runs).
        class_names: Names by class index.
        num_classes: Number of classes.
        size_divisibility: Input height and width must be multiples of this.
        img_size: The long side the model was exported for.
        strides: Detection strides.
        fixed_batch: The exported batch size, or None when dynamic.
        fixed_hw: The exported ``(H, W)``, or None when dynamic.
    """

    backend = "runtime"

    def __init__(
        self,
        path: Path,
        metadata: Mapping[str, Any],
        device: torch.device,
        allow_nms: bool = False,
    ) -> None:
        self.path = Path(path)
        self.metadata = dict(metadata)
        self.device = device
        self.class_names = [str(n) for n in metadata["class_names"]]
        self.num_classes = int(metadata.get("num_classes", len(self.class_names)))
        self.size_divisibility = int(metadata["size_divisibility"])
        self.img_size = int(metadata["img_size"])
        self.strides = [int(s) for s in metadata["strides"]]
        shape = list(metadata["input_shape"])
        self.fixed_batch: int | None = None if shape[0] is None else int(shape[0])
        self.fixed_hw: tuple[int, int] | None = (
            None if shape[2] is None or shape[3] is None else (int(shape[2]), int(shape[3]))
        )
        self.input_dtype = torch.float16 if metadata["precision"] == "fp16" else torch.float32
        #: The graph ends in NMS: ``[B, max_det, 6]`` detections instead of decoded candidates.
        self.nms = bool(metadata.get("nms"))
        if self.nms and not allow_nms:
            raise ConfigError(
                f"{self.path}: exported with nms=true (output [B, max_det, 6]); yoloz's "
                "evaluation and detection take the decoded output: export with nms=false"
            )
        self._open()

    @abc.abstractmethod
    def _open(self) -> None:
        """Opens the model file with the backend (the metadata is read already)."""

    @property
    def config(self) -> dict[str, Any]:
        """A model config as far as the export records it (``name``, ``anchors``)."""
        return {"name": self.metadata.get("model"), "anchors": self.metadata.get("anchors")}

    def input_size(self, img_size: int | None, *, letterbox: bool) -> int:
        """The long input side to run this export at, checked against its shape.

        Args:
            img_size: The side asked for, or None for the exported one.
            letterbox: True when every image is letterboxed into the fixed shape (the
                Predictor): ``img_size`` must then be the exported long side. False for
                rectangular test batches padded up to it: ``img_size`` may not exceed the
                exported short side.

        Returns:
            ``img_size`` (or the exported side when None).

        Raises:
            ConfigError: If the size is not a multiple of `size_divisibility` or does not fit
                a fixed-shape export.
        """
        size = check_img_size(img_size or self.img_size, self.size_divisibility)
        if self.fixed_hw is None:
            return size
        height, width = self.fixed_hw
        if letterbox and img_size and size != max(self.fixed_hw):
            raise ConfigError(
                f"img_size={size}: {self.path} was exported for {height}x{width} inputs; "
                "leave img_size unset or export with dynamic=true"
            )
        if not letterbox and size > min(self.fixed_hw):
            raise ConfigError(
                f"img_size={size} exceeds the {height}x{width} input {self.path} was "
                "exported for; export with dynamic=true to test at that size"
            )
        return max(self.fixed_hw) if letterbox else size

    @property
    def precision(self) -> str:
        """``fp32``, ``fp16`` or ``int8``."""
        return str(self.metadata["precision"])

    def __call__(self, images: Tensor) -> Tensor:
        """Runs the exported model.

        Args:
            images: float ``[B, 3, H, W]`` in 0..1, H and W multiples of `size_divisibility`
                (and at most the exported ``H, W`` for a fixed-shape export).

        Returns:
            Decoded ``[B, N, 5 + nc]`` float32 on the images' device (N that of the padded
            shape for a fixed-shape export); ``[B, max_det, 6]`` detections for an
            ``nms=true`` export.

        Raises:
            ValueError: If the images' shape cannot be run.
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images [B, 3, H, W], got shape {list(images.shape)}")
        height, width = int(images.shape[-2]), int(images.shape[-1])
        multiple = self.size_divisibility
        if height % multiple or width % multiple:
            raise ValueError(
                f"image height and width must be multiples of {multiple}, got {height}x{width}"
            )
        out_device = images.device
        x = self._pad_to_fixed(images.float(), height, width)
        chunk = self.fixed_batch or x.shape[0]
        outputs = []
        for start in range(0, x.shape[0], chunk):
            part = x[start : start + chunk]
            count = part.shape[0]
            if self.fixed_batch is not None and count < self.fixed_batch:
                filler = part.new_full((self.fixed_batch - count, *part.shape[1:]), PAD_VALUE)
                part = torch.cat((part, filler))
            out = self.forward(part.to(self.input_dtype).contiguous())
            outputs.append(out[:count].float())
        return torch.cat(outputs).to(out_device)

    def _pad_to_fixed(self, x: Tensor, height: int, width: int) -> Tensor:
        """Pads ``x`` at the bottom and right to the exported shape (fixed exports only)."""
        if self.fixed_hw is None:
            return x
        fixed_h, fixed_w = self.fixed_hw
        if height > fixed_h or width > fixed_w:
            raise ValueError(
                f"{self.path} was exported for {fixed_h}x{fixed_w} inputs, got {height}x{width}; "
                "letterbox to that size or export with dynamic=true"
            )
        if (height, width) == (fixed_h, fixed_w):
            return x
        return torch.nn.functional.pad(
            x, (0, fixed_w - width, 0, fixed_h - height), value=PAD_VALUE
        )

    @abc.abstractmethod
    def forward(self, x: Tensor) -> Tensor:
        """Runs the backend on an input of exactly the exported shape and dtype.

        Args:
            x: ``[b, 3, H, W]`` in the export's dtype.

        Returns:
            Decoded ``[b, N, 5 + nc]``.
        """

    def describe(self) -> str:
        """One line: backend, device, precision and input shape."""
        shape = self.metadata["input_shape"]
        return (
            f"{self.backend} on {self.device_label()} ({self.precision}, input "
            f"{'x'.join('?' if s is None else str(s) for s in shape)}): {self.path}"
        )

    def device_label(self) -> str:
        """Where the model runs, in words."""
        return str(self.device)


class OnnxRuntimeModel(RuntimeModel):
    """An ONNX model under ONNX Runtime.

    Execution providers: TensorRT, then CUDA, then CPU on a CUDA device when ONNX Runtime has
    them; the CPU provider otherwise. The CPU provider uses as many threads as torch does
    (``torch.get_num_threads()``), so the two compare on equal terms.
    """

    backend = "onnxruntime"

    def _open(self) -> None:
        ort = require_package("onnxruntime", self.backend)
        options = ort.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        self.providers = onnxruntime_providers(ort.get_available_providers(), self.device)
        self.session = ort.InferenceSession(str(self.path), options, providers=self.providers)
        self.input_name = self.session.get_inputs()[0].name

    def forward(self, x: Tensor) -> Tensor:
        """Runs the session on numpy input."""
        out = self.session.run(None, {self.input_name: x.detach().cpu().numpy()})[0]
        return torch.from_numpy(np.ascontiguousarray(out))

    def device_label(self) -> str:
        """The execution providers in use."""
        return ", ".join(self.session.get_providers())


def onnxruntime_providers(available: Sequence[str], device: torch.device) -> list[str]:
    """Execution providers for a device: GPU ones first on CUDA when present, else the CPU.

    Raises:
        ConfigError: If a CUDA device is asked for and ONNX Runtime has no CUDA provider.
    """
    if device.type != "cuda":
        return ["CPUExecutionProvider"]
    gpu = [p for p in ("TensorrtExecutionProvider", "CUDAExecutionProvider") if p in available]
    if not gpu:
        raise ConfigError(
            f"device {device} asked for, but this onnxruntime has only {', '.join(available)}: "
            "pip install onnxruntime-gpu, or use device=cpu"
        )
    return [*gpu, "CPUExecutionProvider"]


class OpenVinoModel(RuntimeModel):
    """An OpenVINO IR (or ONNX) model compiled for the CPU by OpenVINO Runtime."""

    backend = "openvino"

    def _open(self) -> None:
        ov = require_package("openvino", self.backend)
        core = ov.Core()
        config = {"INFERENCE_NUM_THREADS": torch.get_num_threads(), "PERFORMANCE_HINT": "LATENCY"}
        if self.precision != "fp16":
            config["INFERENCE_PRECISION_HINT"] = "f32"
        self.compiled = core.compile_model(str(self.path), "CPU", config)
        self.request = self.compiled.create_infer_request()

    def forward(self, x: Tensor) -> Tensor:
        """Runs one inference request on numpy input."""
        result = self.request.infer({0: x.detach().cpu().numpy()})
        out = next(iter(result.values()))
        return torch.from_numpy(np.array(out, copy=True))

    def device_label(self) -> str:
        """OpenVINO's CPU device."""
        return "OpenVINO CPU"


class TorchScriptModel(RuntimeModel):
    """A traced TorchScript model (``torch.jit.load``) on the CPU or a CUDA device."""

    backend = "torchscript"

    def _open(self) -> None:
        self.module = torch.jit.load(str(self.path), map_location=self.device).eval()

    def forward(self, x: Tensor) -> Tensor:
        """Runs the traced module on the model's device."""
        with torch.no_grad():
            return self.module(x.to(self.device))


class TensorRtModel(RuntimeModel):
    """A serialised TensorRT engine, run on a CUDA device with torch tensors as buffers."""

    backend = "tensorrt"

    def _open(self) -> None:
        if self.device.type != "cuda":
            raise ConfigError(
                f"{self.path}: TensorRT engines run on a CUDA device, not {self.device}"
            )
        trt = require_package("tensorrt", self.backend)
        logger = trt.Logger(trt.Logger.WARNING)
        with trt.Runtime(logger) as runtime:
            self.engine = runtime.deserialize_cuda_engine(self.path.read_bytes())
        if self.engine is None:
            raise ConfigError(f"{self.path}: not a TensorRT engine this TensorRT version can load")
        self.context = self.engine.create_execution_context()
        names = [self.engine.get_tensor_name(i) for i in range(self.engine.num_io_tensors)]
        self.input_name = next(
            n for n in names if self.engine.get_tensor_mode(n) == trt.TensorIOMode.INPUT
        )
        self.output_name = next(n for n in names if n != self.input_name)
        self.output_dtype = (
            torch.float16
            if self.engine.get_tensor_dtype(self.output_name) == trt.DataType.HALF
            else torch.float32
        )

    def forward(self, x: Tensor) -> Tensor:
        """Runs the engine on the current CUDA stream."""
        x = x.to(self.device).contiguous()
        self.context.set_input_shape(self.input_name, tuple(x.shape))
        shape = tuple(self.context.get_tensor_shape(self.output_name))
        out = torch.empty(shape, dtype=self.output_dtype, device=self.device)
        self.context.set_tensor_address(self.input_name, x.data_ptr())
        self.context.set_tensor_address(self.output_name, out.data_ptr())
        stream = torch.cuda.current_stream(self.device)
        if not self.context.execute_async_v3(stream.cuda_stream):
            raise RuntimeError(f"{self.path}: TensorRT execution failed")
        return out


def runtime_class(backend: str) -> type[RuntimeModel]:
    """The `RuntimeModel` subclass of a registered backend, through its row.

    Raises:
        ConfigError: If the row's runtime does not resolve or is not a `RuntimeModel`.
    """
    row = BACKENDS[backend]
    found = row.runtime_class()
    if not issubclass(found, RuntimeModel):
        raise ConfigError(
            f"runtime of backend {backend!r} {row.runtime!r}: not a yoloz.export.runtime."
            "RuntimeModel subclass"
        )
    return found


def load_runtime(
    model_file: str | os.PathLike,
    backend: str | None = None,
    device: str | torch.device = "cpu",
    allow_nms: bool = False,
) -> RuntimeModel:
    """Opens an export of ``yoloz-export`` with a runtime backend.

    Args:
        model_file: The export folder, its ``metadata.yaml`` or its model file.
        backend: A row of `yoloz.export.formats.BACKENDS` (``onnxruntime``, ``openvino``,
            ``torchscript``, ``tensorrt`` or a plugin's); None (or ``auto``) picks the one for
            the export's format.
        device: ``cpu``, ``cuda[:i]`` or ``auto``.
        allow_nms: Open an ``nms=true`` export too (its calls return ``[B, max_det, 6]``
            detections, which yoloz's evaluation and detection do not take).

    Returns:
        The `RuntimeModel`.

    Raises:
        ConfigError: For a missing or inconsistent export, a backend that does not run its
            format, an unusable device, or a runtime package that is not installed.
    """
    metadata, path = read_metadata(model_file)
    chosen = choose_backend(metadata, backend, path)
    target = resolve_device(device)
    return runtime_class(chosen)(path, metadata, target, allow_nms)


def is_runtime(model: Any) -> bool:
    """Whether ``model`` is an exported model (`RuntimeModel`) rather than a torch module."""
    return isinstance(model, RuntimeModel)


class RuntimeModule(L.LightningModule):
    """Tests an exported model with the Trainer, callbacks and outputs of ``yoloz-test``.

    The counterpart of `yoloz.module.YoloZModule` for ``yoloz-test backend=...``: its
    `test_step` runs the runtime on the letterboxed test batch, then the evaluation NMS and the
    letterbox inverse of ``YoloZModule``, so `~yoloz.callbacks.SizeBinnedMAPCallback`, the
    latency callback and the test outputs take it unchanged. There is no loss: an export has no
    raw maps.

    Args:
        runtime: The exported model.
        nms: The evaluation NMS (`yoloz.settings.EVAL` with the test's values).
        img_size: The test image size (long side).
    """

    def __init__(self, runtime: RuntimeModel, nms: NMSSettings, img_size: int) -> None:
        super().__init__()
        self.runtime = runtime
        #: The NMS of `test_step` (its values are stored as ``eval_cfg``, as a checkpoint's).
        self.eval_settings = nms
        self.save_hyperparameters(
            {
                "class_names": list(runtime.class_names),
                "num_classes": runtime.num_classes,
                "img_size": int(img_size),
                "model": runtime.config,
                "eval_cfg": nms.thresholds(),
                "backend": runtime.backend,
                "model_file": str(runtime.path),
            }
        )

    @property
    def eval_img_size(self) -> int:
        """Long side of the test input."""
        return int(self.hparams.img_size)

    @property
    def eval_model(self) -> RuntimeModel:
        """The exported model (what the latency callback times)."""
        return self.runtime

    @property
    def model(self) -> RuntimeModel:
        """The exported model."""
        return self.runtime

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        """Detections in original-image pixels and the targets, as `YoloZModule.test_step`.

        Args:
            batch: ``{"images": uint8 [B, 3, H, W], "meta": [...]}`` of the test loader.
            batch_idx: Index of the batch.

        Returns:
            ``{"preds": [{"boxes", "scores", "labels"}], "target": [{"boxes", "labels"}]}``.
        """
        decoded = self.runtime(batch["images"].float() / 255.0)
        return evaluation_outputs(decoded, batch["meta"], self.eval_settings)
