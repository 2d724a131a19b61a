"""The `Predictor`: a checkpoint, a model or an export behind one call, images in, `Detections` out.

A `Predictor` wraps a detector (from a checkpoint or an in-memory model) with the data
pipeline's letterbox (`yoloz.data.augment.letterbox`, stride-aligned as in
`yoloz.data.dataset.ImageFolderDataset`), detection NMS (`yoloz.ops.DETECT_*` settings) and the
letterbox inverse (`yoloz.ops.detections_to_original`), so its boxes are in the pixels of the
image it was given::

    from yoloz import Predictor

    predictor = Predictor("runs/train/best.ckpt", device="cuda")
    dets = predictor("street.jpg")               # or an RGB uint8 array, or a PIL image
    for box, score, name in zip(dets.boxes, dets.scores, dets.names):
        print(name, float(score), box.tolist())  # xyxy in street.jpg pixels
    batch = predictor([img_a, img_b])            # a list gives a list of `Detections`

`YoloZModule.predict_step` returns the same `yoloz.detections.Detections`, so
``Trainer.predict`` and the `Predictor` agree. What ``yoloz-detect`` reads is `yoloz.sources`';
what it writes, `yoloz.tasks.detect`'s.
"""

from __future__ import annotations

import dataclasses
import os
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from yoloz.data.augment import letterbox
from yoloz.data.dataset import collate, to_chw_rgb
from yoloz.detections import Detections, first_parameter, predict_batch
from yoloz.errors import ConfigError
from yoloz.export.formats import all_backends, model_suffixes
from yoloz.export.metadata import METADATA_FILE
from yoloz.export.runtime import load_runtime
from yoloz.loading import load_for_inference, resolve_device
from yoloz.models import check_img_size, size_divisibility
from yoloz.ops import DEFAULT_IMG_SIZE
from yoloz.settings import DETECT, NMSSettings, SliceOptions, slice_options
from yoloz.slicing import predict_sliced
from yoloz.sources import ImageInput, as_bgr, read_image_bgr

#: Most images per forward pass of `Predictor.predict`.
DEFAULT_BATCH_SIZE = 8


# --------------------------------------------------------------------------- detections


# --------------------------------------------------------------------------- predictor


class Predictor:
    """Runs a detector on images and returns `Detections` in the pixels of each image.

    Build it from a checkpoint (``Predictor("best.ckpt")`` or `Predictor.from_checkpoint`: the
    fused EMA weights, class names and training image size come from the file) or from a model
    (``Predictor(detector, class_names=[...], img_size=640)``; a `YoloZModule` gives its
    evaluation model, names and image size). A model is used as given: put in eval mode and,
    when asked, moved to ``device`` or cast to float16.

    Each image is letterboxed as the data pipeline does for prediction (long side
    ``img_size``, short side padded to a multiple of the model's input multiple,
    `~yoloz.models.Detector.size_divisibility`; see
    `yoloz.data.dataset.ImageFolderDataset`), so the output is that of ``Trainer.predict``
    with `YoloZModule.predict_step`. Only images of the same letterboxed shape share a forward
    pass (at most ``batch_size`` of them): no image is padded for the sake of another, so a
    batch gives what its images give one by one.

    Args:
        model: A checkpoint path, a `YoloZModule`, or a detector mapping float
            ``[B, 3, H, W]`` in 0..1 to decoded ``[B, N, 5 + nc]`` (a
            `~yoloz.models.detector.Detector`, or any callable runtime of one).
        class_names: Names by class index (default: the checkpoint's or module's; else
            ``"0"``, ``"1"``, ...).
        img_size: Long side of the network input, a multiple of the model's
            ``size_divisibility`` (default: the training image size, else 640).
        device: ``auto``, ``cpu``, ``cuda[:i]`` or a `torch.device` (default: ``auto`` for a
            checkpoint, the model's own device for a model).
        half: Run in float16 (CUDA only; ignored on the CPU).
        conf_thres: Score threshold (this and the next five, when given, replace that field
            of ``nms``).
        iou_thres: NMS IoU threshold.
        max_det: Most detections per image.
        multi_label: One candidate per (box, class) above the threshold (YOLOv5's evaluation
            setting; detection keeps each box's best class).
        agnostic: Class-agnostic NMS.
        classes: Keep only these class indices (None: those of ``nms``, all by default).
        nms: The NMS settings (`yoloz.settings.DETECT`: YOLOv5's ``detect.py``; the sliced
            test passes `yoloz.settings.EVAL`).
        batch_size: Most images per forward pass.
        fuse: Fold BatchNorm into the convolutions (checkpoints only; a given model is never
            modified that way).
        slice: Sliced inference (`yoloz.slicing`): a `~yoloz.settings.SliceOptions`, a mapping
            of its fields, or True for its defaults (640 px tiles, overlap 0.2, plus the whole
            image); None or False runs each image whole.
        backend: For a path: ``torch`` (a ``.ckpt``), or a runtime backend (``onnxruntime``,
            ``openvino``, ``torchscript``, ``tensorrt``, a plugin's; `yoloz.export.BACKENDS`)
            for a ``yoloz-export`` folder or model file
            (`yoloz.runtime.load_runtime`; None picks by the path: a checkpoint runs in torch,
            an export in its format's runtime).

    Raises:
        CheckpointError: If the checkpoint is missing, unsafe or not a yoloz checkpoint.
        ConfigError: For an unusable device, image size or threshold.
    """

    def __init__(
        self,
        model: nn.Module | Callable[[Tensor], Tensor] | str | os.PathLike,
        class_names: Sequence[str] | None = None,
        img_size: int | None = None,
        device: str | torch.device | None = None,
        half: bool = False,
        conf_thres: float | None = None,
        iou_thres: float | None = None,
        max_det: int | None = None,
        multi_label: bool | None = None,
        agnostic: bool | None = None,
        classes: Sequence[int] | None = None,
        nms: NMSSettings = DETECT,
        batch_size: int = DEFAULT_BATCH_SIZE,
        fuse: bool = True,
        slice: SliceOptions | Mapping[str, Any] | bool | None = None,
        backend: str | None = None,
    ) -> None:
        changes = {
            "conf_thres": conf_thres,
            "iou_thres": iou_thres,
            "max_det": max_det,
            "multi_label": multi_label,
            "agnostic": agnostic,
            "classes": classes,
        }
        #: The NMS of every prediction: ``nms`` with the fields given one by one replaced.
        self.nms = dataclasses.replace(nms, **{k: v for k, v in changes.items() if v is not None})
        self.checkpoint: Path | None = None
        hparams: Mapping[str, Any] = {}
        if isinstance(model, str | os.PathLike) and uses_runtime(model, backend):
            target = resolve_device("auto" if device is None else device)
            model = load_runtime(model, backend, target)
            target = model.device
            hparams = {
                "class_names": model.class_names,
                "img_size": model.img_size,
                "model": model.config,
            }
        elif isinstance(model, str | os.PathLike):
            self.checkpoint = Path(model).expanduser()
            target = resolve_device("auto" if device is None else device)
            module, model = load_for_inference(self.checkpoint, target, fuse=fuse)
            hparams = module.hparams
        else:
            if hasattr(model, "eval_model") and hasattr(model, "hparams"):  # a YoloZModule
                hparams = model.hparams
                model = model.eval_model
            param = first_parameter(model)
            default = param.device if param is not None else torch.device("cpu")
            target = default if device is None else resolve_device(device)
            if isinstance(model, nn.Module):
                model = model.to(target)
        self.device: torch.device = target
        self.half = bool(half and target.type == "cuda")
        if isinstance(model, nn.Module):
            model = (model.half() if self.half else model).eval()
        self.model: nn.Module | Callable[[Tensor], Tensor] = model
        if class_names is None:
            class_names = hparams.get("class_names") or getattr(model, "class_names", None)
        if class_names is None and hasattr(model, "num_classes"):
            class_names = [str(i) for i in range(int(model.num_classes))]
        self.class_names: list[str] = [str(n) for n in class_names or []]
        config = hparams.get("model") or getattr(model, "config", None)
        self.model_name: str | None = config.get("name") if isinstance(config, Mapping) else None
        #: The input multiple letterboxed images are padded to (the model's size_divisibility).
        self.stride = input_multiple(model, config)
        #: The fixed ``(H, W)`` of an export without dynamic shapes: images are letterboxed into
        #: it exactly (as YOLOv5 does for exported models); None: minimal padding.
        self.fixed_hw: tuple[int, int] | None = getattr(model, "fixed_hw", None)
        if self.fixed_hw is not None:  # a fixed-shape `yoloz.runtime.RuntimeModel`
            self.img_size = model.input_size(img_size, letterbox=True)
        else:
            size = img_size or hparams.get("img_size") or DEFAULT_IMG_SIZE
            self.img_size = check_img_size(size, self.stride)
        #: Sliced inference of `predict` (None: each image whole).
        self.slice: SliceOptions | None = slice_options(slice)
        self.batch_size = max(1, int(batch_size))

    @classmethod
    def from_checkpoint(
        cls,
        path: str | os.PathLike,
        device: str | torch.device = "auto",
        half: bool = False,
        **kwargs: Any,
    ) -> Predictor:
        """A predictor of a training checkpoint (its fused EMA weights when it has them).

        Args:
            path: A ``.ckpt`` written by ``yoloz-train``; loaded with ``weights_only=True``.
            device: ``auto``, ``cpu``, ``cuda[:i]`` or a `torch.device`.
            half: Run in float16 (CUDA only).
            **kwargs: Any other argument of `Predictor` (thresholds, ``img_size``, ...).
        """
        return cls(path, device=device, half=half, **kwargs)

    def __call__(
        self, images: ImageInput | Sequence[ImageInput], bgr: bool = False
    ) -> Detections | list[Detections]:
        """Same as `predict`."""
        return self.predict(images, bgr=bgr)

    def predict(
        self, images: ImageInput | Sequence[ImageInput], bgr: bool = False
    ) -> Detections | list[Detections]:
        """Detects objects in one image or a batch of images.

        Args:
            images: One image or a list/tuple of them; an image is a uint8 ``[h, w, 3]`` RGB
                numpy array (``[h, w]`` grey also works), a PIL image, or an image file path
                (str or `Path`). A uint8 ``[B, h, w, 3]`` array is a batch.
            bgr: Arrays are in OpenCV's BGR order (as from ``cv2.imread``) instead of RGB.

        Returns:
            One `Detections` for one image, a list (same order) for a list or batch; boxes in
            the pixels of each original image. With `slice` set, each image is detected in
            tiles and whole (`yoloz.slicing.predict_sliced`).

        Raises:
            SourceError: If a path cannot be read as an image.
            ValueError: If an array is not uint8 ``[h, w, 3]``.
        """
        if self.slice is None:
            return self.predict_unsliced(images, bgr=bgr)
        batched = isinstance(images, list | tuple) or (
            isinstance(images, np.ndarray) and images.ndim == 4
        )
        items = list(images) if batched else [images]
        results = []
        for item in items:
            img_bgr, path = self._original(item, bgr)
            results.append(predict_sliced(self, img_bgr, self.slice, path))
        return results if batched else results[0]

    def predict_unsliced(
        self, images: ImageInput | Sequence[ImageInput], bgr: bool = False
    ) -> Detections | list[Detections]:
        """As `predict`, each image whole whatever `slice` says (the passes of slicing)."""
        batched = isinstance(images, list | tuple) or (
            isinstance(images, np.ndarray) and images.ndim == 4
        )
        items = list(images) if batched else [images]
        samples = [self._sample(item, bgr) for item in items]
        results: list[Detections | None] = [None] * len(samples)
        by_shape: dict[tuple[int, ...], list[int]] = defaultdict(list)
        for i, sample in enumerate(samples):
            by_shape[tuple(sample["image"].shape)].append(i)
        with torch.inference_mode():
            for indices in by_shape.values():
                for start in range(0, len(indices), self.batch_size):
                    chunk = indices[start : start + self.batch_size]
                    batch = collate([samples[i] for i in chunk])
                    dets = predict_batch(
                        self.model,
                        batch["images"].to(self.device),
                        batch["meta"],
                        self.class_names,
                        self.nms,
                    )
                    for i, det in zip(chunk, dets, strict=True):
                        results[i] = det
        return results if batched else results[0]  # type: ignore[return-value]

    def _original(self, image: ImageInput, bgr: bool) -> tuple[np.ndarray, str | None]:
        """One image as uint8 ``[h, w, 3]`` BGR, and its path when it was given as one."""
        if isinstance(image, str | os.PathLike):
            return read_image_bgr(Path(image)), str(image)
        if type(image).__module__.startswith("PIL."):
            image, bgr = np.asarray(image.convert("RGB")), False
        return as_bgr(image, bgr), None

    def _sample(self, image: ImageInput, bgr: bool) -> dict[str, Any]:
        """One image as the prediction dataset's sample: letterboxed ``[3, H, W]`` and meta."""
        img_bgr, path = self._original(image, bgr)
        # The data pipeline works on BGR (OpenCV's order); to_chw_rgb flips to the model's RGB.
        if self.fixed_hw is not None:
            img, ratio, pad = letterbox(img_bgr, self.fixed_hw, auto=False, stride=self.stride)
        else:
            img, ratio, pad = letterbox(img_bgr, self.img_size, auto=True, stride=self.stride)
        meta = {"path": path, "orig_shape": tuple(img_bgr.shape[:2]), "ratio": ratio, "pad": pad}
        return {"image": to_chw_rgb(img), "meta": meta}


def uses_runtime(path: str | os.PathLike, backend: str | None) -> bool:
    """Whether a model path is run by an export runtime rather than loaded as a checkpoint.

    ``backend`` decides when given (``torch`` or None/``auto`` means: by the path); otherwise
    an export folder (with ``metadata.yaml``) or an exported model file is a runtime's.

    Raises:
        ConfigError: For an unknown backend name.
    """
    backends = all_backends()
    if backend not in (None, "", "auto") and backend not in backends:
        raise ConfigError(f"unknown backend {backend!r}; one of {', '.join(backends)}")
    if backend not in (None, "", "auto"):
        return backend != "torch"
    candidate = Path(path).expanduser()
    return (candidate / METADATA_FILE).is_file() or candidate.suffix in model_suffixes() | {".yaml"}


def input_multiple(model: Any, config: Mapping[str, Any] | None = None) -> int:
    """The multiple a model's input height and width must be.

    A `~yoloz.models.Detector` says it (``size_divisibility``); a runtime that does not (an
    exported model, a stand-in) gets that of its model config, else of the default config
    (`yoloz.models.size_divisibility`).
    """
    value = getattr(model, "size_divisibility", None)
    if value is not None:
        return int(value)
    return size_divisibility(config if isinstance(config, Mapping) else None)


# --------------------------------------------------------------------------- sources


# --------------------------------------------------------------------------- outputs
