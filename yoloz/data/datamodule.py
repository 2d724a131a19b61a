"""Lightning data module: YOLO datasets or the synthetic cones as train/val/test/predict loaders."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import signal
import threading
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from yoloz.classes import single_class_name
from yoloz.data.augment import FilterCounts
from yoloz.data.cache import cache_mode
from yoloz.data.dataset import ImageFolderDataset, YoloDataset, collate
from yoloz.data.errors import DatasetError
from yoloz.data.formats.yolo import DataConfig, SplitIndex, load_data_config, scan_split
from yoloz.data.synthetic import ensure_synthetic_dataset
from yoloz.ops import DEFAULT_IMG_SIZE
from yoloz.plain import to_plain
from yoloz.schema import complete_hyp, hyp_defaults

log = logging.getLogger(__name__)

SYNTHETIC = "synthetic"


def default_hyp() -> dict[str, Any]:
    """Every ``hyp`` key with its default (``conf/hyp/scratch_low.yaml``; `yoloz.schema`)."""
    return hyp_defaults()


def _distributed() -> bool:
    """Whether a torch.distributed process group is running."""
    return torch.distributed.is_available() and torch.distributed.is_initialized()


class TrainSampler(DistributedSampler):
    """Training order as a function of ``(seed, epoch)``, resumable in the middle of an epoch.

    Torch's ``DistributedSampler`` shuffle (a permutation drawn from ``seed + epoch``), also for
    a single process (``num_replicas=1``), so the order does not depend on the global torch
    random state and a resumed run sees the same order. Each item is ``(epoch, position)``:
    `yoloz.data.dataset.YoloDataset` keys its augmentation on both, so the epoch reaches loader
    workers with the key. :meth:`skip_next` drops the first positions of the next iteration
    once (the batches a resumed epoch has already trained on). Lightning's per-epoch
    ``set_epoch`` call is forwarded to ``on_epoch`` (mosaic closing); being a
    ``DistributedSampler``, Lightning keeps it under DDP instead of injecting its own.

    Args:
        dataset: The training dataset (``len`` is needed).
        on_epoch: Called with the epoch by :meth:`set_epoch`.
        num_replicas: World size.
        rank: Global rank of this process.
        seed: Base seed of the order.
    """

    def __init__(
        self,
        dataset: Dataset,
        on_epoch: Callable[[int], None],
        num_replicas: int = 1,
        rank: int = 0,
        seed: int = 0,
    ) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed)
        self._on_epoch = on_epoch
        self._skip = 0

    def set_epoch(self, epoch: int) -> None:
        """Reshuffles for the epoch and updates the epoch-dependent augmentation."""
        super().set_epoch(epoch)
        self._on_epoch(epoch)

    def skip_next(self, positions: int) -> None:
        """The next iteration starts after its first ``positions`` items (once)."""
        self._skip = max(0, int(positions))

    def __iter__(self) -> Iterator[tuple[int, int]]:  # type: ignore[override]
        skip, self._skip = self._skip, 0
        epoch = int(self.epoch)
        for j, position in enumerate(super().__iter__()):
            if j >= skip:
                yield epoch, int(position)


def single_class_index(index: SplitIndex) -> SplitIndex:
    """A copy of a split's index with every label's class set to 0 (``single_cls``).

    Args:
        index: The scanned split; its arrays are not modified.

    Returns:
        The same images and shapes, labels float32 ``[n_i, 5]`` with column 0 all zero.
    """
    labels = []
    for rows in index.labels:
        rows = rows.copy()
        rows[:, 0] = 0
        labels.append(rows)
    return dataclasses.replace(index, labels=labels)


def training_position(trainer: L.Trainer | None) -> tuple[int, int]:
    """(epoch, training batches of it done so far) of a running fit; ``(0, 0)`` without one.

    The batches are Lightning's progress counter ``processed``: a checkpoint written at
    ``on_train_batch_end`` counts its batch, and so does Lightning's stop after a SIGTERM. A
    stop between two epochs (the next one not started) is at batch 0 of the next epoch.
    """
    if trainer is None:
        return 0, 0
    fit_loop = trainer.fit_loop
    epoch = int(trainer.current_epoch)
    if int(fit_loop.epoch_progress.current.started) <= epoch:  # between epochs: the counter
        return epoch, 0  # still holds the finished epoch's batches
    return epoch, int(fit_loop.epoch_loop.batch_progress.current.processed)


@contextlib.contextmanager
def sigint_ignored_in_new_processes(enabled: bool) -> Iterator[None]:
    """Processes started inside the block ignore SIGINT (Ctrl-C); the caller's handler returns.

    A terminal sends Ctrl-C to its whole foreground process group, loader workers included:
    they must leave the decision to the main process (`yoloz.callbacks.InterruptCheckpoint`
    stops the run after the current batch and saves where a resumed run continues). An ignored
    signal stays ignored across fork and exec, so this holds for every start method.
    """
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class WorkerLoader(DataLoader):
    """A DataLoader whose worker processes leave Ctrl-C to the main process."""

    def __iter__(self) -> Iterator[Any]:
        starts_workers = self.num_workers > 0 and (
            self._iterator is None or not self.persistent_workers
        )
        with sigint_ignored_in_new_processes(starts_workers):
            return super().__iter__()


class ResumableTrainLoader(WorkerLoader):
    """The training loader, resumable in the middle of an epoch (Lightning's stateful loader).

    Lightning saves :meth:`state_dict` in every checkpoint and, when a fit restarts from one,
    calls :meth:`load_state_dict` before it iterates: the epoch then continues after the
    batches it had already trained on, so a resumed run equals one never interrupted. The
    sampler must be a `TrainSampler` (its order is a function of seed and epoch, so the state
    is two numbers).

    Args:
        *args: `torch.utils.data.DataLoader`'s.
        position: ``() -> (epoch, batches trained in it)`` of the running fit
            (`training_position` of the trainer).
        **kwargs: `torch.utils.data.DataLoader`'s.
    """

    def __init__(
        self, *args: Any, position: Callable[[], tuple[int, int]] = lambda: (0, 0), **kwargs: Any
    ) -> None:
        super().__init__(*args, **kwargs)
        self.position = position

    def state_dict(self) -> dict[str, int]:
        """``{"epoch", "batches_done", "batch_size"}`` where the fit is now."""
        epoch, done = self.position()
        return {"epoch": epoch, "batches_done": done, "batch_size": int(self.batch_size or 1)}

    def load_state_dict(self, state: Mapping[str, int]) -> None:
        """The next iteration, if it is of the saved epoch, starts after its done batches."""
        sampler = self.sampler
        if not isinstance(sampler, TrainSampler):
            raise DatasetError(f"a resumable training loader needs a TrainSampler, not {sampler}")
        done = int(state.get("batches_done", 0))
        if int(state.get("epoch", -1)) != int(sampler.epoch) or done <= 0:
            return
        sampler.skip_next(done * int(state.get("batch_size", self.batch_size or 1)))
        log.info("resuming epoch %d after its first %d batches", sampler.epoch, done)


class UnpaddedDistributedSampler(DistributedSampler):
    """Evaluation sampler: each rank gets a disjoint share of the dataset, without padding.

    Torch's ``DistributedSampler`` (and the one Lightning injects into val/test loaders) pads the
    dataset to a multiple of the world size, so up to ``num_replicas - 1`` images are evaluated
    twice. Here the positions ``0..N-1`` are cut into consecutive groups of ``group_size`` (the
    rect-val batches of :class:`~yoloz.data.dataset.YoloDataset`) and the groups are dealt to
    the ranks round robin, in order: every position is yielded by exactly one rank, and with
    the loader's batch size equal to ``group_size`` every loader batch is one rect batch, as in
    a single process. Ranks may get one group more than others; evaluation has no per-batch
    collective, so uneven batch counts do not hang. When there are fewer groups than ranks the
    positions are dealt one by one (the collate pads mixed shapes).

    Being a ``DistributedSampler`` subclass, Lightning keeps it instead of injecting its own.

    Args:
        dataset: The evaluation dataset (``len`` is needed).
        num_replicas: World size.
        rank: Global rank of this process.
        group_size: Consecutive positions kept together (the evaluation batch size).

    Raises:
        DatasetError: If the dataset has fewer items than ``num_replicas`` (a rank without
            batches would skip the epoch-end gathers of the others).
    """

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int, group_size: int = 1) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=False)
        n = len(dataset)  # type: ignore[arg-type]
        if n < num_replicas:
            raise DatasetError(
                f"{n} evaluation images for {num_replicas} processes: every process needs at "
                "least one; evaluate with fewer devices"
            )
        group = max(int(group_size), 1)
        if math.ceil(n / group) < num_replicas:
            group = 1
        self.group_size = group
        starts = range(rank * group, n, num_replicas * group)
        self.indices = [i for start in starts for i in range(start, min(start + group, n))]
        self.num_samples = len(self.indices)
        self.total_size = n

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return self.num_samples


class YoloDataModule(L.LightningDataModule):
    """Train/val/test/predict loaders over a YOLO ``data.yaml`` or the synthetic cones.

    Batches are ``{"images": uint8 [B, 3, H, W], "targets": float32 [N, 6], "meta": [...]}``
    (see :func:`yoloz.data.dataset.collate`); val/test meta also carries the original boxes.

    Args:
        data: ``"synthetic"`` or the path of a ``data.yaml``.
        img_size: Network input size (multiple of ``stride``); training images are square.
        batch_size: Training batch size (per process under DDP).
        num_workers: Loader worker processes.
        hyp: Hyperparameters (``conf/hyp`` keys); missing keys, or all with None, take the
            defaults of `yoloz.schema.complete_hyp` (``scratch_low.yaml``).
        val_batch_size: Evaluation batch size; default ``batch_size``.
        rect_val: Evaluate batches of similar aspect ratio at their stride-aligned shape instead
            of padding every image to a square.
        single_cls: Train and evaluate every class as one (YOLOv5's ``--single-cls``): every
            split's labels get class 0 and `class_names` is one name
            (`yoloz.classes.single_class_name`: ``cone`` for cone classes, else ``object``),
            so the model, the loss, validation, the test and its metrics see one class.
        cache_images: Cache the resized training images: ``"ram"`` (or True), ``"disk"``
            (``.npy`` files under ``yoloz.paths.cache_dir()/images``, never beside the data) or
            False/None (decode every time); see `yoloz.data.cache`.
        reduced_decode: Decode training JPEGs at a reduced size (libjpeg's DCT scaling) when
            that still holds ``img_size``: much faster for images far larger than the network
            input, same boxes, pixels that differ by the resampling. Default False (YOLOv5's
            full decode).
        pin_memory: Pin batches when a CUDA device is present.
        persistent_workers: Keep workers alive between epochs (when ``num_workers > 0``).
        stride: The model's input multiple, required (keyword only): the data module asks no
            model. Pass `Detector.size_divisibility` of the model, or, before it is built,
            `yoloz.models.size_divisibility` of its config (what `yoloz.tasks.build` passes).
            Letterboxed shapes are multiples of it.
        seed: Base seed of the augmentation randomness.
        predict_source: Folder, image, .txt list or glob-free path of images for prediction;
            default the test split (or val when there is no test split).
        synthetic: Options of the synthetic dataset (num_images, width, height, seed).
        scan_cache: Use the scan cache in :func:`yoloz.paths.cache_dir`.
        progress: Show progress bars while scanning or generating.
        path: Same as ``data`` when given (the key of ``conf/data/yolo.yaml``, so that
            ``data=yolo data.path=/x/data.yaml`` reads naturally).
    """

    def __init__(
        self,
        data: str | os.PathLike = SYNTHETIC,
        img_size: int = DEFAULT_IMG_SIZE,
        batch_size: int = 16,
        num_workers: int = 2,
        hyp: Mapping[str, Any] | None = None,
        val_batch_size: int | None = None,
        rect_val: bool = True,
        single_cls: bool = False,
        cache_images: bool | str | None = False,
        pin_memory: bool = True,
        persistent_workers: bool = True,
        *,
        stride: int,
        seed: int = 0,
        predict_source: str | os.PathLike | None = None,
        synthetic: Mapping[str, Any] | None = None,
        scan_cache: bool = True,
        progress: bool = True,
        path: str | os.PathLike | None = None,
        reduced_decode: bool = False,
    ) -> None:
        super().__init__()
        if path is not None:
            data = path
        stride = int(stride)
        if img_size % stride:
            raise ValueError(f"img_size {img_size} must be a multiple of the stride {stride}")
        self.data = str(data)
        self.img_size = int(img_size)
        self.batch_size = int(batch_size)
        self.val_batch_size = int(val_batch_size or batch_size)
        self.num_workers = int(num_workers)
        self.hyp = complete_hyp(hyp)
        self.rect_val = rect_val
        self.single_cls = bool(single_cls)
        self.cache_images = cache_mode(cache_images)
        self.reduced_decode = bool(reduced_decode)
        self.pin_memory = pin_memory
        self.persistent_workers = persistent_workers
        self.stride = int(stride)
        self.seed = int(seed)
        self.predict_source = None if predict_source is None else str(predict_source)
        self.synthetic = to_plain(synthetic) or {}
        self.scan_cache = scan_cache
        self.progress = progress
        self._config: DataConfig | None = None
        self._indexes: dict[str, SplitIndex] = {}
        self._datasets: dict[str, Dataset] = {}
        self._epoch_seen: int | None = None

    # ----------------------------------------------------------------- dataset description

    @property
    def data_yaml(self) -> Path:
        """The ``data.yaml`` in use (the synthetic one is generated on first access)."""
        if self.data == SYNTHETIC:
            options = {"progress": self.progress, **self.synthetic}
            return ensure_synthetic_dataset(**options)
        return Path(self.data)

    @property
    def config(self) -> DataConfig:
        """Parsed ``data.yaml`` (read once)."""
        if self._config is None:
            self._config = load_data_config(self.data_yaml)
        return self._config

    @property
    def num_classes(self) -> int:
        """Number of classes (available before ``setup``; 1 with ``single_cls``)."""
        return len(self.class_names)

    @property
    def class_names(self) -> list[str]:
        """Class names, index = class id (available before ``setup``).

        With ``single_cls``, the one name of `yoloz.classes.single_class_name`.
        """
        names = list(self.config.names)
        return [single_class_name(names)] if self.single_cls else names

    def split_index(self, split: str) -> SplitIndex:
        """The validated content of a split (scanned on first use; class 0 with ``single_cls``)."""
        if split not in self._indexes:
            index = scan_split(
                self.config, split, use_cache=self.scan_cache, progress=self.progress
            )
            self._indexes[split] = single_class_index(index) if self.single_cls else index
        return self._indexes[split]

    def train_box_sizes(self) -> np.ndarray:
        """float32 [N, 2] width, height in pixels of every train box at the training size.

        Images are scaled so their long side is ``img_size`` (as the training pipeline does
        before mosaic); used to fit anchors.
        """
        index = self.split_index("train")
        rows = []
        for shape, labels in zip(index.shapes, index.labels, strict=True):
            if len(labels):
                h0, w0 = float(shape[0]), float(shape[1])
                gain = self.img_size / max(h0, w0)
                rows.append(labels[:, 3:5] * np.array([w0 * gain, h0 * gain], np.float32))
        return np.concatenate(rows).astype(np.float32) if rows else np.zeros((0, 2), np.float32)

    # ----------------------------------------------------------------- Lightning hooks

    def prepare_data(self) -> None:
        """Generates the synthetic dataset if needed (rank 0 only under DDP)."""
        _ = self.data_yaml

    def setup(self, stage: str | None = None) -> None:
        """Scans the splits the stage needs and builds their datasets."""
        if stage in (None, "fit"):
            self._dataset("train")
            self._dataset("val")
        if stage == "validate":
            self._dataset("val")
        if stage in (None, "test"):
            self._dataset("test")
        if stage == "predict":
            self._dataset("predict")

    def teardown(self, stage: str) -> None:
        """Logs the box-filter counts of the last training epoch."""
        train = self._datasets.get("train")
        if stage == "fit" and isinstance(train, YoloDataset) and self._epoch_seen is not None:
            log.info("epoch %d %s", self._epoch_seen, self.describe_box_filter())

    def _eval_split(self, split: str) -> str:
        if split == "test" and "test" not in self.config.splits:
            log.warning("%s: no test split; testing on val", self.config.yaml_path)
            return "val"
        return split

    def _dataset(self, split: str) -> Dataset:
        if split in self._datasets:
            return self._datasets[split]
        if split == "predict":
            dataset: Dataset = self._predict_dataset()
        else:
            index = self.split_index(self._eval_split(split))
            dataset = YoloDataset(
                index,
                img_size=self.img_size,
                augment=split == "train",
                hyp=self.hyp,
                stride=self.stride,
                rect=self.rect_val,
                batch_size=self.val_batch_size,
                cache_images=self.cache_images if split == "train" else None,
                seed=self.seed,
                reduced_decode=self.reduced_decode and split == "train",
            )
        self._datasets[split] = dataset
        return dataset

    def _predict_dataset(self) -> ImageFolderDataset:
        if self.predict_source is not None:
            return ImageFolderDataset(self.predict_source, self.img_size, self.stride)
        index = self.split_index(self._eval_split("test"))
        return ImageFolderDataset(index.image_files, self.img_size, self.stride)

    def _loader(
        self,
        dataset: Dataset,
        batch_size: int,
        sampler: torch.utils.data.Sampler | None = None,
        loader: type[WorkerLoader] = WorkerLoader,
        **extra: Any,
    ) -> DataLoader:
        workers = self.num_workers
        return loader(
            dataset,
            batch_size=batch_size,
            sampler=sampler,
            num_workers=workers,
            pin_memory=self.pin_memory and torch.cuda.is_available(),
            persistent_workers=self.persistent_workers and workers > 0,
            collate_fn=collate,
            **extra,
        )

    def train_dataloader(self) -> DataLoader:
        """Shuffled, augmented training batches (a distributed sampler under DDP).

        The sampler forwards Lightning's per-epoch ``set_epoch`` to :meth:`set_epoch`, so the
        mosaic switch changes before any batch of the epoch is produced. The loader is
        resumable mid-epoch (`ResumableTrainLoader`).
        """
        dataset = self._dataset("train")
        trainer = self.trainer
        replicas, rank = (1, 0) if trainer is None else (trainer.world_size, trainer.global_rank)
        sampler = TrainSampler(dataset, self.set_epoch, replicas, rank, self.seed)
        sampler.set_epoch(0 if trainer is None else int(trainer.current_epoch))
        return self._loader(
            dataset,
            self.batch_size,
            sampler,
            loader=ResumableTrainLoader,
            position=lambda: training_position(self.trainer),
        )

    def _eval_loader(self, split: str) -> DataLoader:
        dataset = self._dataset(split)
        trainer = self.trainer
        sampler = None
        if trainer is not None and trainer.world_size > 1 and _distributed():
            sampler = UnpaddedDistributedSampler(
                dataset, trainer.world_size, trainer.global_rank, self.val_batch_size
            )
        return self._loader(dataset, self.val_batch_size, sampler)

    def val_dataloader(self) -> DataLoader:
        """Validation batches (letterboxed, original boxes in meta).

        Under DDP each process evaluates a disjoint share (:class:`UnpaddedDistributedSampler`),
        so every image counts once in the gathered metrics and the synced val loss.
        """
        return self._eval_loader("val")

    def test_dataloader(self) -> DataLoader:
        """Test batches (val when the dataset has no test split), unpadded under DDP."""
        return self._eval_loader("test")

    def predict_dataloader(self) -> DataLoader:
        """Prediction batches: images and meta only."""
        return self._loader(self._dataset("predict"), self.val_batch_size)

    # ----------------------------------------------------------------- epoch-dependent state

    def mosaic_active(self, epoch: int, max_epochs: int | None) -> bool:
        """Whether mosaic is used in ``epoch`` given ``hyp.close_mosaic`` and the epoch count."""
        close = int(self.hyp["close_mosaic"] or 0)
        if close <= 0 or max_epochs is None or max_epochs < 0:
            return True
        return epoch < max_epochs - close

    def set_epoch(self, epoch: int) -> None:
        """Applies the epoch-dependent augmentation (mosaic closing) for ``epoch``.

        Called through the training sampler at every epoch start; logs the box-filter counts
        of the previous epoch and resets them.
        """
        train = self._datasets.get("train")
        if not isinstance(train, YoloDataset):
            return
        if self._epoch_seen is not None and epoch != self._epoch_seen:
            log.info("epoch %d %s", self._epoch_seen, self.describe_box_filter())
            train.reset_filter_counts()
        self._epoch_seen = epoch
        trainer = self.trainer
        max_epochs = None if trainer is None else trainer.max_epochs
        enabled = self.mosaic_active(epoch, max_epochs)
        if enabled != train.mosaic_enabled:
            log.info("epoch %d: mosaic %s", epoch, "on" if enabled else "off (close_mosaic)")
        train.set_mosaic(enabled)

    def box_filter_counts(self) -> FilterCounts:
        """Training boxes kept and dropped by the box filter since the last reset."""
        train = self._datasets.get("train")
        if not isinstance(train, YoloDataset):
            raise DatasetError("box_filter_counts() needs setup('fit') first")
        return train.filter_counts()

    def describe_box_filter(self) -> str:
        """One line: boxes kept and dropped (by reason) by the training box filter."""
        c = self.box_filter_counts()
        return (
            f"box filter: kept {c.kept}, dropped {c.outside} outside the crop, "
            f"{c.small_side} below {self.hyp['min_box_side']} px, "
            f"{c.small_area_ratio} mostly cut off, {c.aspect} too thin"
        )
