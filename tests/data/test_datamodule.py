import lightning as L
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf, open_dict

from yoloz.config import compose
from yoloz.data import DatasetError
from yoloz.data.datamodule import (
    ResumableTrainLoader,
    TrainSampler,
    UnpaddedDistributedSampler,
    WorkerLoader,
    YoloDataModule,
    default_hyp,
    training_position,
)
from yoloz.models import size_divisibility
from yoloz.tasks.build import build_datamodule

SMALL = {"num_images": 30, "width": 320, "height": 192, "seed": 0, "progress": False}
# The data module asks no model: every caller passes the model's input multiple.
STRIDE = size_divisibility()


@pytest.fixture(scope="module")
def dm():
    module = YoloDataModule(
        "synthetic",
        img_size=160,
        batch_size=4,
        num_workers=0,
        synthetic=SMALL,
        progress=False,
        stride=STRIDE,
    )
    module.prepare_data()
    module.setup("fit")
    return module


def test_classes_and_box_sizes(dm):
    assert dm.num_classes == 4
    assert dm.class_names == ["yellow", "blue", "orange", "large_orange"]
    wh = dm.train_box_sizes()
    index = dm.split_index("train")
    assert wh.shape == (index.summary.boxes, 2) and wh.dtype == np.float32
    # 320-wide images at img_size 160: pixels at half the native size.
    native = np.concatenate(index.labels)[:, 3:5] * np.array([320, 192])
    np.testing.assert_allclose(wh, native / 2, rtol=1e-5)


def test_train_batch_format(dm):
    batch = next(iter(dm.train_dataloader()))
    images, targets, meta = batch["images"], batch["targets"], batch["meta"]
    assert images.shape == (4, 3, 160, 160) and images.dtype == torch.uint8
    assert targets.ndim == 2 and targets.shape[1] == 6 and targets.dtype == torch.float32
    assert set(targets[:, 0].long().tolist()) <= {0, 1, 2, 3}
    assert (targets[:, 2:] >= 0).all() and (targets[:, 2:] <= 1).all()
    assert (targets[:, 1] < 4).all() and len(meta) == 4
    for m in meta:
        assert set(m) >= {"path", "image_id", "orig_shape", "ratio", "pad"}
        assert m["orig_shape"] == (192, 320)


def test_val_batch_format(dm):
    batch = next(iter(dm.val_dataloader()))
    assert batch["images"].shape[2:] == (96, 160)  # 320x192 -> stride-aligned rect shape
    for m in batch["meta"]:
        assert m["boxes"].dtype == torch.float32 and m["boxes"].shape[1] == 4
        assert m["labels"].dtype == torch.int64 and len(m["labels"]) == len(m["boxes"])
        assert m["ratio"] == (0.5, 0.5) and m["pad"] == (0, 0)


def test_predict_and_test_batches(dm):
    dm.setup("test")
    assert next(iter(dm.test_dataloader()))["images"].shape[1] == 3
    dm.setup("predict")
    batch = next(iter(dm.predict_dataloader()))
    assert set(batch) == {"images", "meta"} and batch["images"].dtype == torch.uint8


def test_two_workers_give_the_same_format():
    dm = YoloDataModule(
        "synthetic",
        img_size=128,
        batch_size=2,
        num_workers=2,
        synthetic=SMALL,
        progress=False,
        stride=STRIDE,
    )
    dm.setup("fit")
    batches = [b for _, b in zip(range(3), dm.train_dataloader(), strict=False)]
    assert all(b["images"].shape == (2, 3, 128, 128) for b in batches)
    # Workers prefetch ahead, so they have counted at least the boxes of the consumed batches.
    assert dm.box_filter_counts().kept >= sum(len(b["targets"]) for b in batches) > 0


def test_close_mosaic_schedule():
    dm = YoloDataModule("synthetic", hyp={"close_mosaic": 3}, synthetic=SMALL, stride=STRIDE)
    assert [dm.mosaic_active(e, 10) for e in (0, 6, 7, 9)] == [True, True, False, False]
    assert dm.mosaic_active(100, None) and dm.mosaic_active(5, -1)
    assert YoloDataModule("synthetic", synthetic=SMALL, stride=STRIDE).mosaic_active(9, 10)


def test_hyp_file_has_the_scratch_low_values():
    hyp = default_hyp()
    expected = {
        "lr0": 0.01,
        "lrf": 0.01,
        "momentum": 0.937,
        "weight_decay": 0.0005,
        "warmup_epochs": 3.0,
        "warmup_momentum": 0.8,
        "warmup_bias_lr": 0.1,
        "box": 0.05,
        "cls": 0.5,
        "obj": 1.0,
        "anchor_t": 4.0,
        "hsv_h": 0.015,
        "hsv_s": 0.7,
        "hsv_v": 0.4,
        "translate": 0.1,
        "scale": 0.5,
        "fliplr": 0.5,
        "mosaic": 1.0,
        "mixup": 0.0,
    }
    assert {k: hyp[k] for k in expected} == expected
    assert hyp["min_box_side"] <= 2.0


@pytest.mark.parametrize("name", ["synthetic_cones", "yolo"])
def test_data_configs_instantiate(name, tmp_path):
    from importlib import resources

    import hydra

    text = resources.files("yoloz.conf").joinpath("data", f"{name}.yaml").read_text()
    root = OmegaConf.create({"data": OmegaConf.create(text), "img_size": 640})
    if name == "yolo":
        root.data.path = str(YoloDataModule("synthetic", synthetic=SMALL, stride=STRIDE).data_yaml)
    else:
        root.data.synthetic = SMALL
    # Like yoloz.tasks.build.build_datamodule: the stride comes from the caller, not the file.
    module = hydra.utils.instantiate(root.data, stride=STRIDE, _convert_="all")
    assert isinstance(module, YoloDataModule) and module.num_classes == 4
    assert module.hyp["mosaic"] == 1.0 and module.img_size == 640


def test_stride_is_the_callers_and_required():
    assert YoloDataModule("synthetic", synthetic=SMALL, stride=STRIDE).stride == STRIDE == 32
    assert YoloDataModule("synthetic", img_size=48, synthetic=SMALL, stride=16).stride == 16
    with pytest.raises(ValueError, match="multiple of the stride 32"):
        YoloDataModule("synthetic", img_size=48, synthetic=SMALL, stride=STRIDE)
    with pytest.raises(TypeError, match="stride"):
        YoloDataModule("synthetic", synthetic=SMALL)  # type: ignore[call-arg]
    cfg = compose("train", ["model=yoloz_n", "data=synthetic_cones", "img_size=96"])
    with open_dict(cfg):
        cfg.data.synthetic = SMALL
    built = build_datamodule(cfg, batch_size=2)
    assert built.stride == size_divisibility(cfg.model) == 16  # yoloz_n computes no P5


def test_missing_data_yaml_is_a_dataset_error(tmp_path):
    with pytest.raises(DatasetError, match="data.yaml not found"):
        _ = YoloDataModule(str(tmp_path / "nope.yaml"), stride=STRIDE).num_classes


class _Recorder(L.LightningModule):
    """Smallest module that consumes batches and records the mosaic flag per epoch."""

    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen: dict[int, list[bool]] = {}

    def training_step(self, batch, batch_idx):
        assert batch["images"].dtype == torch.uint8 and batch["targets"].shape[1] == 6
        flags = [m["mosaic"] for m in batch["meta"]]
        self.seen.setdefault(self.current_epoch, []).extend(flags)
        return (self.weight * batch["images"].float().mean()).sum()

    def validation_step(self, batch, batch_idx):
        assert "boxes" in batch["meta"][0]

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.0)


@pytest.mark.parametrize("workers", [0, 2])
def test_trainer_closes_mosaic_for_the_last_epochs(workers):
    dm = YoloDataModule(
        "synthetic",
        img_size=96,
        batch_size=2,
        num_workers=workers,
        synthetic=SMALL,
        hyp={"close_mosaic": 1},
        progress=False,
        stride=STRIDE,
    )
    module = _Recorder()
    trainer = L.Trainer(
        max_epochs=3,
        limit_train_batches=3,
        limit_val_batches=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    trainer.fit(module, datamodule=dm)
    assert all(module.seen[0]) and all(module.seen[1])
    assert not any(module.seen[2]) and len(module.seen[2]) == 6


def test_val_loader_under_a_distributed_sampler_pads_mixed_shapes(
    tmp_path, good_label, make_dataset, write_image
):
    from torch.utils.data import DataLoader, DistributedSampler

    from yoloz.data.dataset import YoloDataset, collate
    from yoloz.data.formats.yolo import load_data_config, scan_split

    data = make_dataset(tmp_path, {f"val/i{k}": good_label for k in range(4)}, splits=("val",))
    for k, (h, w) in enumerate([(48, 64), (64, 48), (50, 100), (100, 50)]):
        write_image(tmp_path / "images" / "val" / f"i{k}.jpg", h, w)
    raw = data.read_text().replace("val: images/val", "val: images/val\ntrain: images/val")
    data.write_text(raw)
    index = scan_split(load_data_config(data), "val", progress=False)
    ds = YoloDataset(index, img_size=128, rect=True, batch_size=2)
    sampler = DistributedSampler(ds, num_replicas=2, rank=1, shuffle=False)
    for batch in DataLoader(ds, batch_size=2, sampler=sampler, collate_fn=collate):
        assert batch["images"].shape[2] % 32 == 0 and batch["images"].shape[3] % 32 == 0
        assert len(batch["meta"]) == 2


def test_train_order_is_a_function_of_seed_and_epoch_and_resumes_mid_epoch():
    epochs: list[int] = []
    sampler = TrainSampler(range(10), epochs.append, seed=3)
    torch.manual_seed(0)
    first = list(sampler)
    torch.manual_seed(1)  # the global torch state does not enter
    assert list(TrainSampler(range(10), epochs.append, seed=3)) == first
    assert {e for e, _ in first} == {0} and sorted(p for _, p in first) == list(range(10))
    sampler.set_epoch(1)
    second = list(sampler)
    assert epochs == [1] and {e for e, _ in second} == {1} and second != first
    sampler.skip_next(4)
    assert list(sampler) == second[4:]  # once
    assert list(sampler) == second
    shares = [list(TrainSampler(range(10), epochs.append, 2, r, seed=3)) for r in range(2)]
    assert sorted(p for share in shares for _, p in share) == list(range(10))


class _FitLoopAt:
    """The parts of a Lightning trainer `training_position` reads."""

    def __init__(self, epoch: int, epochs_started: int, batches_processed: int) -> None:
        from types import SimpleNamespace as Node

        self.current_epoch = epoch
        self.fit_loop = Node(
            epoch_progress=Node(current=Node(started=epochs_started)),
            epoch_loop=Node(batch_progress=Node(current=Node(processed=batches_processed))),
        )


@pytest.mark.parametrize(
    ("epoch", "started", "processed", "position"),
    [
        (0, 1, 5, (0, 5)),  # in the first epoch
        (1, 2, 3, (1, 3)),  # in the second
        (1, 1, 13, (1, 0)),  # between the two: the counter still holds the first epoch's 13
        (0, 0, 0, (0, 0)),  # before the fit starts
    ],
)
def test_training_position_is_zero_batches_between_epochs(epoch, started, processed, position):
    assert training_position(_FitLoopAt(epoch, started, processed)) == position
    assert training_position(None) == (0, 0)


def test_the_training_loader_state_resumes_its_own_epoch_only():
    sampler = TrainSampler(range(10), lambda epoch: None, seed=3)
    sampler.set_epoch(1)
    whole = list(sampler)
    loader = ResumableTrainLoader(list(range(10)), batch_size=2, sampler=sampler)
    loader.position = lambda: (1, 2)
    state = loader.state_dict()
    assert state == {"epoch": 1, "batches_done": 2, "batch_size": 2}
    loader.load_state_dict(state)
    assert list(sampler) == whole[4:]
    loader.load_state_dict({**state, "epoch": 0})  # another epoch's state: the whole epoch
    assert list(sampler) == whole
    with pytest.raises(DatasetError, match="TrainSampler"):
        ResumableTrainLoader(list(range(4)), batch_size=2).load_state_dict(state)


def _sigint_disposition(_: int) -> int:
    import signal

    return int(signal.getsignal(signal.SIGINT) == signal.SIG_IGN)


def test_loader_workers_ignore_ctrl_c_and_the_main_process_keeps_its_handler():
    import signal

    def handler(signum, frame):
        raise AssertionError("not called")

    previous = signal.signal(signal.SIGINT, handler)
    try:
        loader = WorkerLoader(_IgnoredSigint(4), batch_size=None, num_workers=2)
        assert sorted(int(x) for x in loader) == [1, 1, 1, 1]
        assert signal.getsignal(signal.SIGINT) is handler
    finally:
        signal.signal(signal.SIGINT, previous)


class _IgnoredSigint(torch.utils.data.Dataset):
    """Item ``k``: 1 where the process producing it ignores SIGINT."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, k: int) -> int:
        return _sigint_disposition(k)


@pytest.mark.parametrize("group", [1, 3, 4])
@pytest.mark.parametrize("world", [2, 3, 4, 8])
@pytest.mark.parametrize("n", [2, 5, 7, 8, 10, 33, 101])
def test_unpadded_sampler_yields_every_index_once(n, world, group):
    if n < world:
        with pytest.raises(DatasetError, match="fewer devices"):
            UnpaddedDistributedSampler(range(n), world, 0, group)
        return
    shares = [list(UnpaddedDistributedSampler(range(n), world, r, group)) for r in range(world)]
    assert sorted(i for share in shares for i in share) == list(range(n))  # no padding, no loss
    assert all(share and share == sorted(share) for share in shares)
    assert [len(UnpaddedDistributedSampler(range(n), world, r, group)) for r in range(world)] == [
        len(share) for share in shares
    ]
    if -(-n // group) >= world:  # whole groups: each loader batch is one rect batch
        for share in shares:
            batches = [share[k : k + group] for k in range(0, len(share), group)]
            assert all(len({i // group for i in b}) == 1 for b in batches)
            assert all(b[0] % group == 0 for b in batches)
        assert max(map(len, shares)) - min(map(len, shares)) <= group


def test_eval_loaders_use_the_unpadded_sampler_under_ddp(dm, monkeypatch):
    from types import SimpleNamespace

    from lightning.pytorch.utilities.data import _is_dataloader_shuffled
    from torch.utils.data.distributed import DistributedSampler

    import yoloz.data.datamodule as datamodule

    assert not isinstance(dm.val_dataloader().sampler, DistributedSampler)  # one process
    monkeypatch.setattr(datamodule, "_distributed", lambda: True)
    dm.setup("test")
    seen: dict[str, list[int]] = {"val": [], "test": []}
    for rank in (0, 1):
        monkeypatch.setattr(dm, "trainer", SimpleNamespace(world_size=2, global_rank=rank))
        for split, loader in (("val", dm.val_dataloader()), ("test", dm.test_dataloader())):
            # Lightning keeps a DistributedSampler subclass instead of injecting a padded one.
            assert isinstance(loader.sampler, UnpaddedDistributedSampler)
            assert isinstance(loader.sampler, DistributedSampler)
            assert not _is_dataloader_shuffled(loader)
            seen[split] += [m["image_id"] for b in loader for m in b["meta"]]
    for split, ids in seen.items():
        assert sorted(ids) == list(range(len(dm.split_index(split).image_files))), split


@pytest.mark.slow
def test_ddp_two_processes_use_the_epoch_aware_distributed_sampler(tmp_path):
    import subprocess
    import sys
    import textwrap

    script = tmp_path / "ddp.py"
    script.write_text(
        textwrap.dedent(f"""
        import lightning as L, torch
        from yoloz.data.datamodule import TrainSampler, YoloDataModule

        class M(L.LightningModule):
            def __init__(self):
                super().__init__()
                self.w = torch.nn.Parameter(torch.zeros(1))
            def training_step(self, batch, i):
                sampler = self.trainer.train_dataloader.sampler
                assert isinstance(sampler, TrainSampler), type(sampler)
                mosaic = all(m["mosaic"] for m in batch["meta"])
                assert mosaic == (self.current_epoch == 0), (self.current_epoch, mosaic)
                return self.w.sum() * 0 + batch["images"].float().mean() * self.w.sum()
            def configure_optimizers(self):
                return torch.optim.SGD(self.parameters(), lr=0.0)

        if __name__ == "__main__":
            dm = YoloDataModule("synthetic", img_size=64, batch_size=2, num_workers=0,
                                synthetic={SMALL!r}, hyp={{"close_mosaic": 1}}, progress=False,
                                stride={STRIDE})
            trainer = L.Trainer(max_epochs=2, limit_train_batches=2, limit_val_batches=0,
                                accelerator="cpu", devices=2, strategy="ddp", logger=False,
                                enable_checkpointing=False, enable_progress_bar=False)
            trainer.fit(M(), datamodule=dm)
            print("DDP OK", trainer.global_rank)
    """)
    )
    result = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=300, cwd=tmp_path
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "DDP OK 0" in result.stdout
