"""Export of trained (or untrained preset) detectors to a runtime format (ONNX, TorchScript, ...).

``yoloz-export`` runs `export`; in Python::

    from yoloz.export import export

    result = export(ckpt="runs/train/run/best.ckpt", format="onnx")
    result.model_file        # runs/train/run/best_onnx/model.onnx
    result.check             # {"max_abs_diff": ..., "tolerance": ..., "images": 4, ...}

The EMA weights of a checkpoint (its evaluation model) are exported with BatchNorm folded in.
The graph maps float ``[B, 3, H, W]`` in 0..1 to the decoded ``[B, N, 5 + nc]`` of the eager
model. Each export is a folder with the model file(s) and ``metadata.yaml``
(`yoloz.export.metadata`), and is checked after writing: the runtime's outputs on a few real
images are compared with PyTorch's, and the export fails above a tolerance
(`yoloz.export.checking`). What each format offers, and its writer, come from its row of
`yoloz.export.formats.FORMATS` (a plugin's rows included): this module has no per-format code.

``int8=true`` quantises statically on ``calib_images`` training images of ``calib``: an ONNX
export with ONNX Runtime's QDQ post-training quantisation (per-channel int8 weights, uint8
activations, min/max calibration), an OpenVINO export with OpenVINO's own quantiser (NNCF);
in both the detect head's convolutions and the decode stay in float
(`yoloz.export.quantize`).
"""

from __future__ import annotations

import copy
import datetime
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from yoloz.classes import CONE_CLASSES
from yoloz.errors import ConfigError
from yoloz.export.checking import calibration_images, check_images, self_check
from yoloz.export.formats import (
    BACKENDS,
    FORMATS,
    HALF_NONE,
    HALF_ON_CUDA,
    INTERMEDIATE_ONNX,
    Format,
    WriteRequest,
    get_format,
    plugin_of,
)
from yoloz.export.metadata import METADATA_FILE, file_sha256, write_metadata
from yoloz.export.nms import GraphNMS
from yoloz.loading import load_for_inference
from yoloz.models import build_model, build_model_from_config, list_models, model_summary
from yoloz.ops import DEFAULT_IMG_SIZE
from yoloz.provenance import code_version
from yoloz.settings import DETECT, EVAL, GRAPH, NMSSettings

log = logging.getLogger(__name__)


@dataclass
class ExportResult:
    """What `export` wrote.

    Attributes:
        folder: The export folder.
        model_file: The model file (``model.onnx``, ``model.xml``, ...).
        metadata_file: ``metadata.yaml``.
        metadata: Its contents.
        check: The self-check's figures (empty when ``check=False``).
    """

    folder: Path
    model_file: Path
    metadata_file: Path
    metadata: dict[str, Any]
    check: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Source:
    """The model to export and what is known about it."""

    model: nn.Module
    class_names: list[str]
    img_size: int
    name: str | None
    checkpoint: Path | None
    preset: str | None
    params: int


def export(
    ckpt: str | os.PathLike | None = None,
    model: str | Mapping[str, Any] | nn.Module | None = None,
    format: str = "onnx",  # noqa: A002 - the name users of YOLOv5's export know
    img_size: int | Sequence[int] | None = None,
    batch: int = 1,
    dynamic: bool | None = None,
    half: bool = False,
    simplify: bool = False,
    nms: bool = False,
    out: str | os.PathLike | None = None,
    int8: bool = False,
    calib: str | os.PathLike | None = None,
    calib_images: int = 100,
    device: str = "cpu",
    check: bool = True,
    num_classes: int | None = None,
    overwrite: bool = False,
    conf_thres: float | None = None,
    iou_thres: float | None = None,
    max_det: int | None = None,
) -> ExportResult:
    """Exports a checkpoint's fused EMA model, or an untrained preset, to a runtime format.

    Args:
        ckpt: A ``yoloz-train`` checkpoint (``weights_only`` loading).
        model: A preset name (``yoloz_s``, ...) or a model config instead of a checkpoint
            (random weights, for benchmarking runtimes), or a `~yoloz.models.Detector`
            (exported as it is, fused; a copy, the given model is left unchanged).
        format: A row of `yoloz.export.formats.FORMATS`: ``onnx``, ``torchscript``,
            ``openvino``, ``tensorrt`` (CUDA and TensorRT), or a plugin's.
        img_size: Input long side (square input), or ``[H, W]``; default the checkpoint's
            training image size (640 for a preset). Multiples of the model's
            ``size_divisibility``.
        batch: Batch size of a fixed-shape export.
        dynamic: Batch, height and width symbolic (any input up to what memory allows), so
            the export letterboxes as the checkpoint does and gives its results. None (the
            default): dynamic, except with ``nms`` (a fixed batch). A fixed shape (False)
            letterboxes every image into it: detections drift from the checkpoint's.
        half: fp16, as the format's row says (onnx/torchscript/tensorrt trace in fp16 on a
            CUDA device; openvino stores fp16 weights).
        simplify: Run onnxslim on the ONNX graph (onnx and the formats written through ONNX).
        nms: NMS inside the graph (`yoloz.export.nms.GraphNMS`): the graph returns
            ``[B, max_det, 6]`` detections (x1, y1, x2, y2, score, class; zero rows after the
            last) for a runtime of its own; yoloz's commands take the default decoded
            ``[B, N, 5 + nc]`` (``nms=false``) and run `yoloz.ops.non_max_suppression`. Needs
            a fixed batch (``dynamic=false``).
        out: The export folder (default: beside the checkpoint, ``<stem>_<format>[_int8]``;
            ``runs/export/<preset>_<format>[_int8]`` for a preset).
        int8: Static int8 quantisation (the formats with a quantiser: onnx and openvino),
            calibrated on ``calib``.
        calib: ``data.yaml`` (its train split), an image folder, or ``synthetic`` (the
            synthetic cones).
        calib_images: Calibration images (the first of the sorted list).
        device: Where the model is traced (``cpu``; ``cuda`` for half and TensorRT).
        check: Compare the runtime's outputs with PyTorch's after export.
        num_classes: Classes of a preset model (default 4, the cones').
        overwrite: Replace an existing export folder's files.
        conf_thres: Score threshold of the in-graph NMS (``nms=true``); this and the next two
            replace that field of `yoloz.settings.GRAPH` (0.25, 0.45, 300 rows).
        iou_thres: IoU threshold of the in-graph NMS.
        max_det: Rows per image of the in-graph NMS.

    Returns:
        The `ExportResult`.

    Raises:
        ConfigError: For a bad option, a missing runtime package, or a failed self-check.
        CheckpointError: If ``ckpt`` is not a yoloz checkpoint.
    """
    row = get_format(format)
    dynamic = (row.dynamic and not nms) if dynamic is None else bool(dynamic)
    _check_options(row, int8, half, nms, device, dynamic, batch)
    if int8 and calib is None:  # before the model is loaded: the error comes at once
        raise ConfigError("int8=true needs calib=data.yaml (or an image folder, or synthetic)")
    source = _load_source(ckpt, model, num_classes)
    shape = _input_shape(img_size or source.img_size, source.model, batch)
    folder = _export_folder(out, source, row.name, int8, overwrite)
    target = torch.device(device)
    traced_in_half = half and row.half == HALF_ON_CUDA
    net = _prepare(source.model, target, traced_in_half)
    given = {"conf_thres": conf_thres, "iou_thres": iou_thres, "max_det": max_det}
    graph_nms = NMSSettings.from_mapping(
        {key: value for key, value in given.items() if value is not None}, GRAPH
    )
    nms_settings = None
    if nms:
        nms_settings = graph_nms
        net = GraphNMS(net, nms_settings).eval()
    dtype = torch.float16 if traced_in_half else torch.float32
    example = torch.full((batch, 3, *shape), 0.5, device=target, dtype=dtype)
    model_path = folder / row.model_file
    request = WriteRequest(
        format=row,
        model=net,
        example=example,
        path=model_path,
        dynamic=dynamic,
        half=half,
        simplify=simplify,
        calibration=(
            calibration_images(calib, calib_images, shape, source.model, dynamic) if int8 else None
        ),
        onnx_path=folder / INTERMEDIATE_ONNX if row.via_onnx else None,
    )
    calibration = row.write(request)
    if request.onnx_path is not None:
        request.onnx_path.unlink(missing_ok=True)
    if calibration is not None:
        calibration["source"] = str(calib)
    fmt = row.name
    precision = "int8" if int8 else ("fp16" if half else "fp32")
    metadata = _metadata(source, fmt, model_path, shape, batch, dynamic, precision, calibration)
    if plugin_of(fmt) is not None:  # loading it without the plugin names the module to install
        metadata["plugin"] = plugin_of(fmt)
    if nms_settings is not None:
        metadata.update(
            nms=True,
            nms_settings=nms_settings.thresholds(),
            output="detections [B, max_det, 6]: x1, y1, x2, y2 (pixels), score, class; "
            "zero rows after the last detection",
        )
    metadata_file = write_metadata(folder, metadata)
    result = ExportResult(folder, model_path, metadata_file, metadata)
    if check:
        reference = source.model
        if nms_settings is not None:
            reference = GraphNMS(copy.deepcopy(source.model), nms_settings).eval()
        result.check = self_check(
            reference, folder, check_images(calib, shape, source.model, dynamic), target
        )
        metadata["check"] = result.check
        write_metadata(folder, metadata)
    return result


# ----------------------------------------------------------------------- options and input


def _check_options(
    row: Format, int8: bool, half: bool, nms: bool, device: str, dynamic: bool, batch: int
) -> None:
    """Validates the options that depend on the format's row.

    Raises:
        ConfigError: For an option the format does not offer, or a bad combination.
    """
    fmt = row.name
    if row.backend not in BACKENDS:
        raise ConfigError(
            f"format={fmt} is run by backend {row.backend!r}, which is not registered; one of "
            f"{', '.join(BACKENDS)}"
        )
    if nms and dynamic:
        raise ConfigError("nms=true needs a fixed batch: export it with dynamic=false")
    if dynamic and not row.dynamic:
        raise ConfigError(f"format={fmt} has a fixed input shape: export it with dynamic=false")
    if nms and int8:
        raise ConfigError("choose nms=true or int8=true: int8 exports return decoded candidates")
    if int8 and not row.int8:
        with_int8 = " or ".join(f.name for f in FORMATS.values() if f.int8)
        raise ConfigError(f"int8=true works for format={with_int8}, not {fmt}")
    if int8 and half:
        raise ConfigError("choose int8=true or half=true, not both")
    if half and row.half == HALF_NONE:
        with_half = " or ".join(f.name for f in FORMATS.values() if f.half != HALF_NONE)
        raise ConfigError(f"half=true works for format={with_half}, not {fmt}")
    on_cuda = str(device).startswith("cuda")
    if half and row.half == HALF_ON_CUDA and not on_cuda:
        raise ConfigError(f"half=true for format={fmt} needs device=cuda (fp16 runs on GPUs)")
    if on_cuda and not torch.cuda.is_available():
        raise ConfigError(f"device={device} asked for, but CUDA is not available here")
    if int(batch) < 1:
        raise ConfigError(f"batch must be >= 1, got {batch}")


def _load_source(
    ckpt: str | os.PathLike | None,
    preset: str | Mapping[str, Any] | nn.Module | None,
    num_classes: int | None,
) -> _Source:
    """The fused eval-mode model of a checkpoint (EMA weights) or of an untrained preset."""
    if (ckpt is None) == (preset is None):
        raise ConfigError("give ckpt=PATH (a trained model) or model=PRESET (untrained), not both")
    if ckpt is not None:
        path = Path(ckpt).expanduser()
        module, net = load_for_inference(path, "cpu", fuse=True)
        hparams = module.hparams
        return _Source(
            net,
            [str(n) for n in hparams.class_names],
            int(hparams.img_size),
            hparams.model.get("name"),
            path,
            None,
            sum(p.numel() for p in module.eval_model.parameters()),
        )
    classes = int(num_classes or len(CONE_CLASSES))
    names = list(CONE_CLASSES) if classes == len(CONE_CLASSES) else [str(i) for i in range(classes)]
    if isinstance(preset, nn.Module):
        net = copy.deepcopy(preset)
        name = str(getattr(net, "config", {}).get("name") or "model")
        classes = int(net.num_classes)
        names = (
            list(CONE_CLASSES) if classes == len(CONE_CLASSES) else [str(i) for i in range(classes)]
        )
    elif isinstance(preset, Mapping):
        net = build_model_from_config(preset, classes)
        name = str(preset.get("name") or "model")
    else:
        if preset not in list_models():
            raise ConfigError(f"unknown model {preset!r}; one of {', '.join(list_models())}")
        net, name = build_model(preset, classes), str(preset)
    params = sum(p.numel() for p in net.parameters())  # before fusing, as results.json counts
    return _Source(net.eval().fuse(), names, DEFAULT_IMG_SIZE, name, None, name, params)


def _input_shape(img_size: int | Sequence[int], model: nn.Module, batch: int) -> tuple[int, int]:
    """``(H, W)`` of the export input, checked against the model's multiple."""
    if isinstance(img_size, int | np.integer) or (isinstance(img_size, str) and img_size.isdigit()):
        shape = (int(img_size), int(img_size))
    else:
        values = [int(v) for v in img_size]
        if len(values) == 1:
            values = values * 2
        if len(values) != 2:
            raise ConfigError(f"img_size is one side or [height, width], got {list(img_size)}")
        shape = (values[0], values[1])
    multiple = int(model.size_divisibility)
    if any(side <= 0 or side % multiple for side in shape):
        raise ConfigError(
            f"img_size must be a multiple of {multiple} (the model's stride), got "
            f"{shape[0]}x{shape[1]}"
        )
    return shape


def _export_folder(
    out: str | os.PathLike | None, source: _Source, fmt: str, int8: bool, overwrite: bool
) -> Path:
    """The export folder, created; an existing export in it is kept unless ``overwrite``."""
    suffix = f"_{fmt}" + ("_int8" if int8 else "")
    if out is not None:
        folder = Path(out).expanduser()
    elif source.checkpoint is not None:
        folder = source.checkpoint.parent / f"{source.checkpoint.stem}{suffix}"
    else:
        folder = Path("runs/export") / f"{source.preset}{suffix}"
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"out={folder}: a file, not a folder")
    if (folder / METADATA_FILE).exists() and not overwrite:
        raise ConfigError(f"{folder}: holds an export already; pass overwrite=true or another out=")
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _prepare(model: nn.Module, device: torch.device, half: bool) -> nn.Module:
    """A fused eval-mode copy on ``device`` without gradients (fp16 when ``half``)."""
    net = copy.deepcopy(model).to(device).eval()
    if hasattr(net, "head") and hasattr(net.head, "_grids"):
        net.head._grids.clear()  # no cached grid constant in the traced graph
    for p in net.parameters():
        p.requires_grad_(False)
    return net.half() if half else net


# --------------------------------------------------------------------------- images


# ---------------------------------------------------------------------------- checking


# ---------------------------------------------------------------------------- metadata


def _metadata(
    source: _Source,
    fmt: str,
    model_path: Path,
    shape: tuple[int, int],
    batch: int,
    dynamic: bool,
    precision: str,
    calibration: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """The ``metadata.yaml`` contents of an export."""
    net = source.model
    summary = model_summary(net, img_size=shape)
    multiple = int(net.size_divisibility)
    input_shape = [None, 3, None, None] if dynamic else [int(batch), 3, *shape]
    return {
        "format": fmt,
        "model_file": model_path.name,
        "model": source.name,
        "class_names": list(source.class_names),
        "num_classes": len(source.class_names),
        "strides": [int(s) for s in net.head.stride.tolist()],
        "size_divisibility": multiple,
        "anchors": [[[float(v) for v in a] for a in level] for level in net.head.anchors.tolist()],
        "img_size": int(max(shape)),
        "input_shape": input_shape,
        "export_shape": [int(batch), 3, *shape],
        "dynamic": bool(dynamic),
        "precision": precision,
        "nms": False,
        "input": "float [B, 3, H, W] RGB in 0..1",
        "output": "decoded [B, N, 5 + nc]: cx, cy, w, h (pixels), objectness, class probabilities",
        "letterbox": {
            "fill": 114,
            "multiple": multiple,
            "fixed_shape": "padded at the bottom and right to input_shape" if not dynamic else None,
        },
        "thresholds": {"detect": DETECT.thresholds(), "eval": EVAL.thresholds()},
        "source": {
            "checkpoint": None if source.checkpoint is None else str(source.checkpoint),
            "sha256": None if source.checkpoint is None else file_sha256(source.checkpoint),
            "preset": source.preset,
        },
        "params": int(source.params),
        "gflops": float(summary["gflops"]),
        "calibration": dict(calibration) if calibration else None,
        "versions": _versions(fmt),
        "exported": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def _versions(fmt: str) -> dict[str, str]:
    """Versions of yoloz, torch and the packages the format used."""
    out = {"yoloz": code_version()["yoloz"] or "unknown", "torch": str(torch.__version__)}
    for package in FORMATS[fmt].packages:
        try:
            out[package] = version(package)
        except PackageNotFoundError:
            continue
    return out
