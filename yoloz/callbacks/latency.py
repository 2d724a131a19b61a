"""Batch-1 latency of the study's protocol, measured on the test device during testing."""

from __future__ import annotations

import copy
import dataclasses
import itertools
import logging
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, Protocol, runtime_checkable

import lightning as L
import numpy as np
import torch
from torch import Tensor, nn

from yoloz.host import HostLoad, cpu_model
from yoloz.models.summary import count_gflops
from yoloz.ops import non_max_suppression
from yoloz.registry import CALLBACKS
from yoloz.settings import EVAL, LATENCY, LatencySettings, NMSSettings


@runtime_checkable
class RuntimeModel(Protocol):
    """What the callback needs of an exported model (`yoloz.export.runtime.RuntimeModel`).

    It is timed as it is (fused, in its own precision); its parameter and FLOP counts come
    from the export's metadata.
    """

    backend: str
    precision: str
    metadata: dict[str, Any]
    device: torch.device

    def __call__(self, images: Tensor) -> Tensor:
        """Decoded ``[B, N, 5 + nc]`` predictions of float ``[B, 3, H, W]`` images."""
        ...

    def device_label(self) -> str:
        """The device it runs on, in words."""
        ...


log = logging.getLogger(__name__)

WHEN = ("start", "end")
PHASES = ("preprocess", "inference", "nms", "total")
# Logged besides the ``*_ms*`` timings; the rest of the results describe the run.
LOGGED_FIGURES = ("fps", "params", "gflops")


@CALLBACKS.register("latency")
class LatencyCallback(L.Callback):
    """Times pre-processing, inference and NMS of single images, as the study does.

    Protocol: a deep copy of the model the module evaluates (``pl_module.eval_model``: the EMA
    weights when the module keeps them; ``pl_module.model`` with ``use_ema=False``) with
    BatchNorm folded into the convolutions (``.fuse()``; a model without ``fuse`` is an error
    while ``fuse`` is on), in eval mode on the module's device, fp16 on a GPU when ``half``
    (else fp32).
    Images come one at a time (batch 1) from the test dataloader at the test image size,
    letterboxed already. ``warmup`` untimed images, then ``num_images`` timed ones (the loader
    is cycled when it has fewer). Each phase is timed with ``time.perf_counter`` and, on a
    GPU, ``torch.cuda.synchronize`` before every reading:

    - preprocess: uint8 ``[3, H, W]`` to the device, to float (or half), ``/ 255``, add batch
      (and, with ``channels_last``, to that memory format);
    - inference: the model's forward pass to decoded ``[1, N, 5 + nc]``;
    - nms: :func:`yoloz.ops.non_max_suppression` with the tested module's evaluation settings
      (its ``eval_settings``; `yoloz.settings.EVAL` without) unless ``nms`` is given;
    - total: the sum of the three.

    Median, 90th percentile and mean of each, FPS (1000 / median total), parameters (of the
    unfused model), GFLOPs at the test size, the device name and the precision are logged as
    ``test/latency_ms`` (median total), ``test/latency_ms_p90``, ``test/inference_ms``, ... and
    kept in :attr:`results`. Runs on the global-zero process only.

    Args:
        num_images: timed images.
        warmup: untimed images first.
        when: "start" or "end" of the test epoch.
        use_ema: time ``pl_module.eval_model`` (the EMA weights when there are any); False
            times ``pl_module.model``, the raw weights.
        half: fp16 on CUDA devices (ignored on the CPU).
        fuse: fold BatchNorm first (the study's deployed form).
        channels_last: run model and input in channels-last memory format (on the 2-core CPU
            1.1-1.34x faster for yolov5_s and yoloz_s; off by default, as YOLOv5 measures in
            the contiguous layout).
        nms: The timed NMS; None: the tested module's (`evaluation_settings`).
        log: log the numbers through the module (off for use outside a Trainer).
    """

    def __init__(
        self,
        num_images: int = LATENCY.num_images,
        warmup: int = LATENCY.warmup,
        when: str = "end",
        use_ema: bool = True,
        half: bool = LATENCY.half,
        fuse: bool = True,
        channels_last: bool = LATENCY.channels_last,
        nms: NMSSettings | None = None,
        log: bool = True,
    ) -> None:
        super().__init__()
        if when not in WHEN:
            raise ValueError(f"when must be one of {WHEN}, got {when!r}")
        #: The protocol (validated: `yoloz.settings.LatencySettings`).
        self.settings = LatencySettings(num_images, warmup, half, channels_last)
        self.when = when
        self.use_ema = use_ema
        self.fuse = fuse
        self.memory_format = (
            torch.channels_last if self.settings.channels_last else torch.contiguous_format
        )
        self.nms = nms
        self.log = log
        self.results: dict[str, Any] = {}

    @property
    def num_images(self) -> int:
        """Timed images (`settings`)."""
        return self.settings.num_images

    @property
    def warmup(self) -> int:
        """Untimed images first (`settings`)."""
        return self.settings.warmup

    @property
    def half(self) -> bool:
        """fp16 on CUDA devices (`settings`)."""
        return self.settings.half

    def arguments(self) -> dict[str, Any]:
        """The constructor's arguments that rebuild this callback (e.g. as a subclass)."""
        return {
            **dataclasses.asdict(self.settings),
            "when": self.when,
            "use_ema": self.use_ema,
            "fuse": self.fuse,
            "nms": self.nms,
            "log": self.log,
        }

    @classmethod
    def from_settings(cls, settings: LatencySettings, **kwargs: Any) -> LatencyCallback:
        """The callback of a command's ``latency`` node (`yoloz.settings.latency_settings`).

        Args:
            settings: The protocol.
            **kwargs: The other arguments (``nms``, ``when``, ...).
        """
        return cls(**dataclasses.asdict(settings), **kwargs)

    def on_test_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Measures here when ``when="start"``."""
        if self.when == "start":
            self._measure_and_log(trainer, pl_module)

    def on_test_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Measures here when ``when="end"``."""
        if self.when == "end":
            self._measure_and_log(trainer, pl_module)

    def _measure_and_log(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        loaders = trainer.test_dataloaders
        loader = loaders[0] if isinstance(loaders, (list, tuple)) else loaders
        if loader is None:
            raise RuntimeError("LatencyCallback needs a test dataloader to draw images from")
        source = self.model_to_time(pl_module)
        nms = self.nms or evaluation_settings(pl_module)
        self.results = self.measure(source, _images_of(loader), pl_module.device, nms)
        print(format_latency(self.results))
        if self.log:
            numbers = {
                f"test/{k}": float(v)
                for k, v in self.results.items()
                if "_ms" in k or k in LOGGED_FIGURES
            }
            pl_module.log_dict(numbers, sync_dist=False, rank_zero_only=True)

    def model_to_time(self, pl_module: L.LightningModule) -> nn.Module | RuntimeModel:
        """The model the module evaluates (``eval_model``), or ``model`` with ``use_ema=False``.

        An exported model (`yoloz.export.runtime.RuntimeModel`, as a
        `yoloz.export.runtime.RuntimeModule` evaluates) is timed as it is: already fused, in its
        own precision.

        Raises:
            TypeError: the module does not offer that model as an ``nn.Module``.
        """
        name = "eval_model" if self.use_ema else "model"
        model = getattr(pl_module, name, None)
        if isinstance(model, RuntimeModel):
            return model
        if not isinstance(model, nn.Module):
            raise TypeError(
                f"LatencyCallback times {type(pl_module).__name__}.{name}, which must be the "
                f"detector (an nn.Module), got {type(model).__name__}"
            )
        return model

    @torch.inference_mode(False)
    def measure(
        self,
        model: nn.Module | RuntimeModel,
        images: Iterator[Tensor],
        device: torch.device | str,
        nms: NMSSettings | None = None,
    ) -> dict[str, Any]:
        """Runs the protocol on a model and an endless stream of uint8 ``[3, H, W]`` images.

        Args:
            model: the detector (left untouched; a fused copy is timed), or an exported
                `yoloz.export.runtime.RuntimeModel` (timed as it is, in its own precision).
            images: uint8 images, letterboxed to the test size.
            device: where to run.
            nms: the timed NMS (default: the callback's ``nms``, else `yoloz.settings.EVAL`).

        Returns:
            The flat results dict (ms figures, fps, params, gflops, device, precision,
            backend, ...).
        """
        device = torch.device(device)
        nms = nms or self.nms or EVAL
        on_gpu = device.type == "cuda"
        if isinstance(model, RuntimeModel):
            timed, half = model, model.precision == "fp16"
            batchnorm_layers = 0
            params, gflops = int(model.metadata["params"]), float(model.metadata["gflops"])
            precision, backend = model.precision, model.backend
            on_gpu = model.device.type == "cuda"
            device = model.device
        else:
            half = bool(self.half and on_gpu)
            timed = self._prepare(model, device, half)
            batchnorm_layers = sum(
                isinstance(m, nn.modules.batchnorm._BatchNorm) for m in timed.modules()
            )
            params = sum(p.numel() for p in model.parameters())
        first = next(images)
        size = (int(first.shape[-2]), int(first.shape[-1]))
        if isinstance(model, RuntimeModel):
            gflops = gflops_at_shape(gflops, exported_shape(model.metadata), size)
        else:
            gflops = _gflops(timed, size)
            if half:
                timed.half()
            precision, backend = ("fp16" if half else "fp32"), "torch"
        sync: Callable[[], None] = (lambda: torch.cuda.synchronize(device)) if on_gpu else _no_op
        dtype = torch.float16 if half and backend == "torch" else torch.float32
        samples = {phase: [] for phase in PHASES}
        # Decoded before the clock starts, so loader workers do not share the cores with it.
        pool = list(itertools.islice(_chain_first(first, images), self.warmup + self.num_images))
        with torch.no_grad(), HostLoad() as load:
            for i, image in enumerate(pool):
                times = self._time_one(timed, image, device, dtype, sync, nms)
                if i >= self.warmup:
                    for phase, value in zip(PHASES, times, strict=True):
                        samples[phase].append(value)
        results = self._summarise(samples, params, gflops, size, device, half, batchnorm_layers)
        results.update(precision=precision, backend=backend)
        results.update(load.describe(torch.get_num_threads()))
        if load.under_load:
            log.warning(
                "latency measured under load: other processes used %.0f%% of the %s cores "
                "while it was timed; the figure is not comparable",
                100 * float(load.other_share or 0.0),
                results["cpu_count"],
            )
        if isinstance(model, RuntimeModel):
            results.update(device=model.device_label(), memory_format="runtime", fused=True)
        return results

    def _prepare(self, model: nn.Module, device: torch.device, half: bool) -> nn.Module:
        """A fused eval-mode copy on the device (fp32; halved after the FLOP count)."""
        timed = copy.deepcopy(model).float().to(device).eval()
        if self.fuse:
            if not callable(getattr(timed, "fuse", None)):
                raise TypeError(
                    f"LatencyCallback(fuse=True) needs a model with .fuse(); "
                    f"{type(timed).__name__} has none (pass fuse=False to time it unfused)"
                )
            timed = timed.fuse()
        for p in timed.parameters():
            p.requires_grad_(False)
        return timed.to(memory_format=self.memory_format)

    def _time_one(
        self,
        model: nn.Module | RuntimeModel,
        image: Tensor,
        device: torch.device,
        dtype: torch.dtype,
        sync: Callable[[], None],
        nms: NMSSettings,
    ) -> tuple[float, float, float, float]:
        """Milliseconds of pre-processing, inference, NMS and their sum for one image."""
        sync()
        t0 = time.perf_counter()
        x = image.to(device, non_blocking=True).to(dtype).div_(255.0).unsqueeze(0)
        x = x.contiguous(memory_format=self.memory_format)
        sync()
        t1 = time.perf_counter()
        out = model(x)
        if not isinstance(out, Tensor):
            raise TypeError(
                "the timed model must return decoded [1, N, 5 + nc] predictions in eval mode, "
                f"got {type(out).__name__}"
            )
        sync()
        t2 = time.perf_counter()
        non_max_suppression(out, nms)
        sync()
        t3 = time.perf_counter()
        pre, inf, nms = (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3
        return pre, inf, nms, pre + inf + nms

    def _summarise(
        self,
        samples: dict[str, list[float]],
        params: int,
        gflops: float,
        size: tuple[int, int],
        device: torch.device,
        half: bool,
        batchnorm_layers: int,
    ) -> dict[str, Any]:
        """Median, p90 and mean per phase and the descriptive fields."""
        out: dict[str, Any] = {}
        for phase in PHASES:
            values = np.asarray(samples[phase])
            key = "latency_ms" if phase == "total" else f"{phase}_ms"
            out[key] = float(np.median(values))
            out[f"{key}_p90"] = float(np.percentile(values, 90))
            out[f"{key}_mean"] = float(values.mean())
        out["fps"] = 1000.0 / out["latency_ms"] if out["latency_ms"] > 0 else float("inf")
        out.update(
            {
                "params": int(params),
                "gflops": float(gflops),
                "img_size": list(size),
                "batch_size": 1,
                "num_images": self.num_images,
                "warmup": self.warmup,
                "fused": bool(self.fuse),
                "batchnorm_layers": batchnorm_layers,
                "memory_format": "channels_last"
                if self.memory_format == torch.channels_last
                else "contiguous",
                "device": device_name(device),
                "precision": "fp16" if half else "fp32",
            }
        )
        return out


def evaluation_settings(pl_module: Any) -> NMSSettings:
    """The evaluation NMS of a tested module (its ``eval_settings``; `yoloz.settings.EVAL`).

    `yoloz.module.YoloZModule`, `yoloz.export.runtime.RuntimeModule` and the sliced test's
    module keep theirs there, so latency times the NMS that the mAP was computed with.
    """
    settings = getattr(pl_module, "eval_settings", None)
    return settings if isinstance(settings, NMSSettings) else EVAL


def _no_op() -> None:
    """Synchronisation on the CPU: nothing to wait for."""


def exported_shape(metadata: Mapping[str, Any]) -> tuple[int, int]:
    """``(H, W)`` an exported model's GFLOPs were counted at (its export input shape)."""
    shape = metadata.get("export_shape")
    if shape:
        return int(shape[-2]), int(shape[-1])
    side = int(metadata["img_size"])
    return side, side


def gflops_at_shape(gflops: float, counted_at: tuple[int, int], size: tuple[int, int]) -> float:
    """GFLOPs counted at one input shape, at another: in proportion to the pixels.

    Exact for these fully convolutional detectors at sizes that are multiples of their largest
    stride (torch's counter counts convolutions and matrix products, whose work is per output
    pixel), so an exported model's footer matches the torch model's at the same input.
    """
    return gflops * (size[0] * size[1]) / (counted_at[0] * counted_at[1])


def _gflops(model: nn.Module, size: tuple[int, int]) -> float:
    """GFLOPs of one forward pass at ``size`` (the model summary's counter)."""
    return float(count_gflops(model, size))


def _images_of(loader: Any) -> Iterator[Tensor]:
    """Endless single uint8 images ``[3, H, W]`` from a loader of batches, cycling it."""
    while True:
        produced = False
        for batch in loader:
            images = batch["images"] if isinstance(batch, dict) else batch[0]
            for image in images:
                produced = True
                yield image
        if not produced:
            raise RuntimeError("the test dataloader yielded no images to time")


def _chain_first(first: Tensor, rest: Iterator[Tensor]) -> Iterator[Tensor]:
    """``first`` followed by ``rest``."""
    yield first
    yield from rest


def device_name(device: torch.device) -> str:
    """A readable device description (GPU model, or CPU model and thread count)."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU {cpu_model()} ({torch.get_num_threads()} threads)"


def format_latency(results: dict[str, Any]) -> str:
    """A short table of the latency results."""
    lines = [
        f"Latency, batch 1, {results['img_size'][0]}x{results['img_size'][1]}, "
        f"{results['precision']}, {results['device']} ({results['num_images']} images after "
        f"{results['warmup']} warm-up):",
        f"  {'phase':<11}{'median':>9}{'p90':>9}{'mean':>9}  ms",
    ]
    for phase in PHASES:
        key = "latency_ms" if phase == "total" else f"{phase}_ms"
        lines.append(
            f"  {phase:<11}{results[key]:9.2f}{results[key + '_p90']:9.2f}"
            f"{results[key + '_mean']:9.2f}"
        )
    lines.append(
        f"  FPS {results['fps']:.1f}, {results['params']:,} parameters, "
        f"{results['gflops']:.3g} GFLOPs"
    )
    if results.get("under_load"):
        share = 100 * float(results.get("host_other_share") or 0.0)
        lines.append(f"  UNDER LOAD: other processes used {share:.0f}% of the cores meanwhile")
    return "\n".join(lines)
