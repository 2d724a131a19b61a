"""The sliced test: a checkpoint on a test split with sliced inference on the original images.

``yoloz-test ... slice=true slice.size=640`` runs `evaluate_sliced` (the command chooses it over
`yoloz.tasks.test.evaluate` when the ``slice`` node is enabled). The plain test feeds the metric
letterboxed batches; slicing needs each image at its full resolution, so `SlicedEvalModule`
takes the test batches only for their metadata (path, ground truth, letterbox) and detects in
the image file through a sliced `yoloz.inference.Predictor` with the evaluation NMS settings
(``conf_thres`` 0.001, ``iou_thres`` 0.6, ``max_det`` 300, multi-label). Everything after the
detections is the plain test's: the same `~yoloz.callbacks.SizeBinnedMAPCallback` (so
``results.json`` has the same keys: ``map50``, ``map50_small``, ... and the ``*_input`` bins in
the pixels of the whole image's letterbox), ``predictions.json``, ``metrics.csv`` and the plots.
The latency is that of the sliced predictor, an original image in memory to merged detections
(`SlicedLatencyCallback`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import lightning as L
import numpy as np
import torch
from omegaconf import DictConfig

from yoloz.callbacks import LatencyCallback
from yoloz.callbacks.latency import device_name
from yoloz.errors import ConfigError
from yoloz.export.runtime import is_runtime
from yoloz.inference import Predictor
from yoloz.ops import targets_from_meta
from yoloz.settings import NMSSettings, SliceOptions, slice_options
from yoloz.slicing import describe, tile_windows
from yoloz.sources import read_image_bgr
from yoloz.tasks.test import finish_test, prepare_test

log = logging.getLogger(__name__)


class SlicedEvalModule(L.LightningModule):
    """A `YoloZModule`'s evaluation model tested with sliced inference on the image files.

    ``test_step`` returns what `YoloZModule.test_step` returns (``{"preds", "target"}`` in
    original pixels, for `~yoloz.callbacks.SizeBinnedMAPCallback`), with the predictions of a
    sliced `~yoloz.inference.Predictor` run on ``meta["path"]`` of each image; the batch's
    letterboxed images are not used (the plots draw on them). The hyperparameters are the
    module's (class names, image size, model config), so the test callbacks and ``run_test``
    read them as usual.

    Args:
        module: The `YoloZModule` (its ``eval_model``, the EMA weights when it has them).
        options: The slicing.
        nms: The NMS of each pass (`yoloz.settings.EVAL` unless the test changed it), and of
            the merge with ``options.merge_iou`` and ``options.agnostic``.
        batch_size: Most passes (tiles) per forward pass.
    """

    def __init__(
        self,
        module: Any,
        options: SliceOptions,
        nms: NMSSettings,
        batch_size: int = 16,
    ) -> None:
        super().__init__()
        self.save_hyperparameters(dict(module.hparams), logger=False)
        #: Long side of the whole image's letterbox (the tested module's test size).
        self.eval_img_size = int(module.eval_img_size)
        #: The detector (an ``nn.Module``, or an export's `yoloz.export.runtime.RuntimeModel`).
        self.detector: Any = module.eval_model
        self.options = options
        #: The NMS of every pass (`yoloz.settings.EVAL` with the test's values).
        self.eval_settings = nms
        self.batch_size = int(batch_size)
        self._predictor: Any = None

    @property
    def eval_model(self) -> Any:
        """The detector that is tested (timed by the latency callback, summarised in results)."""
        return self.detector

    def predictor(self, model: Any = None) -> Any:
        """A sliced `~yoloz.inference.Predictor` of ``model`` (default: the tested detector).

        An exported model (`yoloz.export.runtime.RuntimeModel`) runs on its own device.
        """
        model = self.detector if model is None else model
        return Predictor(
            model,
            class_names=list(self.hparams.class_names),
            img_size=None if getattr(model, "fixed_hw", None) else self.eval_img_size,
            device=getattr(model, "device", None) if is_runtime(model) else self.device,
            batch_size=self.batch_size,
            slice=self.options,
            nms=self.eval_settings,
        )

    def on_test_start(self) -> None:
        """Builds the predictor on the test device."""
        self._predictor = self.predictor()

    def test_step(self, batch: Mapping[str, Any], batch_idx: int) -> dict[str, Any]:
        """Sliced detections of each image of the batch, read from its file.

        Returns:
            ``{"preds": [{"boxes" [n, 4] xyxy original px, "scores" [n], "labels" [n]}],
            "target": [{"boxes", "labels"}]}`` as `YoloZModule.test_step` returns them.
        """
        if self._predictor is None:
            self._predictor = self.predictor()
        preds = []
        for meta in batch["meta"]:
            det = self._predictor(meta["path"])
            preds.append({"boxes": det.boxes, "scores": det.scores, "labels": det.labels})
        return {"preds": preds, "target": targets_from_meta(batch["meta"])}


class SlicedLatencyCallback(LatencyCallback):
    """Batch-1 latency of sliced inference: a decoded original image to merged detections.

    A fused copy of the tested detector in a sliced `~yoloz.inference.Predictor` (the
    evaluation NMS settings) runs the test images one at a time from memory (decoding is not
    timed): letterboxing of every pass, the forward passes (tiles of one shape batched), NMS
    of each pass and the merge. ``warmup`` untimed images, then ``num_images`` timed ones
    (the test images cycled). The results have the keys of `LatencyCallback` that apply
    (``latency_ms`` median, ``latency_ms_p90``, ``latency_ms_mean``, ``fps``, ``device``,
    ...) plus ``passes_per_image`` and ``slice``; the phases are not timed apart.

    Args:
        options: The slicing.
        **kwargs: `LatencyCallback` arguments (``num_images``, ``warmup``, ``half``, ...).
    """

    def __init__(self, options: SliceOptions, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.options = options

    def _measure_and_log(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        loaders = trainer.test_dataloaders
        loader = loaders[0] if isinstance(loaders, list | tuple) else loaders
        paths = _image_paths(loader, self.warmup + self.num_images)
        if not paths:
            raise RuntimeError("SlicedLatencyCallback needs test images to time")
        self.results = self.measure_sliced(pl_module, paths, pl_module.device)
        print(format_sliced_latency(self.results))
        if self.log:
            numbers = {f"test/{k}": float(v) for k, v in self.results.items() if "_ms" in k}
            pl_module.log_dict(numbers, sync_dist=False, rank_zero_only=True)

    @torch.inference_mode(False)
    def measure_sliced(
        self, pl_module: Any, paths: list[str], device: torch.device | str
    ) -> dict[str, Any]:
        """Times the sliced predictor of ``pl_module`` (a `SlicedEvalModule`) on image files.

        Returns:
            The flat results dict (ms figures, fps, passes per image, device, precision, ...).
        """
        model = self.model_to_time(pl_module)
        if is_runtime(model):  # an export: timed as it is, in its own precision
            timed, device, precision = model, model.device, model.precision
        else:
            device = torch.device(device)
            half = bool(self.half and device.type == "cuda")
            timed = self._prepare(model, device, half)
            timed = timed.half() if half else timed
            precision = "fp16" if half else "fp32"
        on_gpu = torch.device(device).type == "cuda"
        predictor = pl_module.predictor(timed)
        images = {p: read_image_bgr(p) for p in dict.fromkeys(paths)}
        samples: list[float] = []
        passes: list[int] = []
        with torch.no_grad():
            for i in range(self.warmup + self.num_images):
                img = images[paths[i % len(paths)]]
                if on_gpu:
                    torch.cuda.synchronize(device)
                start = time.perf_counter()
                predictor(img, bgr=True)
                if on_gpu:
                    torch.cuda.synchronize(device)
                if i >= self.warmup:
                    samples.append((time.perf_counter() - start) * 1e3)
                    passes.append(_passes(img.shape[:2], self.options))
        values = np.asarray(samples)
        median = float(np.median(values))
        return {
            "latency_ms": median,
            "latency_ms_p90": float(np.percentile(values, 90)),
            "latency_ms_mean": float(values.mean()),
            "fps": 1000.0 / median if median > 0 else float("inf"),
            "passes_per_image": float(np.mean(passes)),
            "img_size": [int(pl_module.eval_img_size)] * 2,
            "batch_size": 1,
            "num_images": self.num_images,
            "warmup": self.warmup,
            "fused": bool(self.fuse),
            "device": timed.device_label() if is_runtime(timed) else device_name(device),
            "precision": precision,
            "backend": getattr(timed, "backend", "torch") if is_runtime(timed) else "torch",
            "protocol": "sliced: decoded original image to merged detections",
            "slice": self.options.to_dict(),
        }


def _passes(shape: tuple[int, int], options: SliceOptions) -> int:
    """Forward passes (tiles and the whole image) of sliced inference on an image of shape."""
    height, width = int(shape[0]), int(shape[1])
    windows = tile_windows(height, width, options.size, options.overlap)
    if windows == [(0, 0, width, height)]:
        return 1
    return len(windows) + int(options.full)


def _image_paths(loader: Any, count: int) -> list[str]:
    """The file paths of up to ``count`` test images, in loader order."""
    paths: list[str] = []
    for batch in loader:
        for meta in batch["meta"]:
            paths.append(str(meta["path"]))
            if len(paths) >= count:
                return paths
    return paths


def format_sliced_latency(results: Mapping[str, Any]) -> str:
    """One line of the sliced latency results."""
    return (
        f"Latency (sliced, batch 1, {results['passes_per_image']:.1f} passes per image at "
        f"{results['img_size'][0]} px, {results['precision']}, {results['device']}, "
        f"{results['num_images']} images after {results['warmup']} warm-up): median "
        f"{results['latency_ms']:.1f} ms, p90 {results['latency_ms_p90']:.1f} ms"
    )


def evaluate_sliced(cfg: DictConfig) -> dict[str, Any]:
    """Runs ``yoloz-test`` with sliced inference (``slice.enabled`` in ``conf/test.yaml``).

    The checkpoint, dataset, thresholds and outputs are those of `yoloz.tasks.test.evaluate`;
    ``results.json`` also records ``slice`` (the options).

    Returns:
        The results written to ``results.json``.

    Raises:
        CheckpointError: If the checkpoint is missing, unsafe or not a yoloz checkpoint.
        ConfigError: For a bad setting (slicing options included) or a dataset whose classes
            differ from the model's.
        DatasetError: If the dataset cannot be used.
    """
    options = slice_options(cfg.get("slice"))
    if options is None:
        raise ConfigError("evaluate_sliced needs slice.enabled=true")
    setup = prepare_test(cfg)  # a checkpoint, or an export's runtime
    log.info("testing %s on %s, %s", setup.ckpt, setup.origin, describe(options))
    print(f"yoloz-test: {describe(options)}")
    sliced = SlicedEvalModule(setup.module, options, setup.nms, batch_size=int(cfg.batch_size))
    setup.callbacks = [sliced_latency(c, options) for c in setup.callbacks]
    return finish_test(cfg, setup, sliced, extra={"slice": options.to_dict()})


def sliced_latency(callback: Any, options: SliceOptions) -> Any:
    """A test callback for the sliced test: a plain `LatencyCallback` becomes its sliced twin.

    The `SlicedLatencyCallback` keeps the protocol of the config's ``callbacks.latency`` entry
    (images, warm-up, precision, ...); every other callback (a subclass of the latency
    callback included) is returned as it is.
    """
    if type(callback) is not LatencyCallback:
        return callback
    return SlicedLatencyCallback(options, **callback.arguments())
