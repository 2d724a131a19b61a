"""Callback-test fixtures: a tiny detector and module following the Detector and module contracts.

Also a loader of letterboxed images and the predictions the tiny module makes for them.
"""

from __future__ import annotations

from collections.abc import Callable

import lightning as L
import pytest
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from yoloz.ops import boxes_to_input, boxes_to_original


class TinyDetector(nn.Module):
    """Conv + BN stem and a 1x1 head; eval output is decoded [B, N, 5 + nc] at stride 8."""

    def __init__(self, num_classes: int = 2) -> None:
        super().__init__()
        self.num_classes = num_classes
        self.conv = nn.Conv2d(3, 8, 3, stride=8, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(8)
        self.head = nn.Conv2d(8, 5 + num_classes, 1)
        self.fused = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.conv(x)
        y = y if self.fused else self.bn(y)
        raw = self.head(torch.relu(y))  # [B, 5 + nc, H/8, W/8]
        b, c, h, w = raw.shape
        raw = raw.permute(0, 2, 3, 1).reshape(b, h * w, c).sigmoid()
        gy, gx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        grid = torch.stack((gx, gy), -1).reshape(1, h * w, 2).to(raw) * 8 + 4
        xy = grid + (raw[..., :2] - 0.5) * 8
        wh = raw[..., 2:4] * 32
        return torch.cat((xy, wh, raw[..., 4:]), -1)

    def fuse(self) -> TinyDetector:
        """Folds the BatchNorm into the convolution."""
        scale = self.bn.weight / torch.sqrt(self.bn.running_var + self.bn.eps)
        self.conv.weight = nn.Parameter(self.conv.weight * scale[:, None, None, None])
        self.conv.bias = nn.Parameter(self.bn.bias - self.bn.running_mean * scale)
        self.fused = True
        return self


def make_meta(index: int, size: int = 64) -> dict:
    """Letterbox geometry of an original 48 x 96 image in a size x size input, with boxes."""
    h0, w0 = 48, 96
    gain = min(size / h0, size / w0)
    ratio = (round(w0 * gain) / w0, round(h0 * gain) / h0)
    pad = ((size - round(w0 * gain)) / 2, (size - round(h0 * gain)) / 2)
    g = torch.Generator().manual_seed(index)
    n = int(torch.randint(0, 5, (1,), generator=g))
    xy = torch.rand(n, 2, generator=g) * torch.tensor([70.0, 30.0])
    wh = torch.rand(n, 2, generator=g) * 20 + 3
    return {
        "path": f"img{index}.png",
        "image_id": index,
        "orig_shape": (h0, w0),
        "ratio": ratio,
        "pad": pad,
        "boxes": torch.cat((xy, xy + wh), 1),
        "labels": torch.randint(0, 2, (n,), generator=g),
    }


class TinySet(Dataset):
    def __init__(self, n: int = 12, size: int = 64) -> None:
        self.n, self.size = n, size

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        g = torch.Generator().manual_seed(100 + i)
        image = torch.randint(0, 256, (3, self.size, self.size), generator=g, dtype=torch.uint8)
        return {"image": image, "meta": make_meta(i, self.size)}


def collate(items: list[dict]) -> dict:
    return {
        "images": torch.stack([it["image"] for it in items]),
        "meta": [it["meta"] for it in items],
    }


def _loader(n: int = 12, batch_size: int = 4) -> DataLoader:
    return DataLoader(TinySet(n), batch_size=batch_size, collate_fn=collate)


def _fake_predictions(meta: dict) -> dict:
    """Jittered copies of the ground truth plus one false alarm, via the input frame."""
    g = torch.Generator().manual_seed(1000 + meta["image_id"])
    boxes = boxes_to_input(meta["boxes"], meta["ratio"], meta["pad"])
    boxes = boxes + torch.randn(boxes.shape, generator=g)
    boxes = torch.cat((boxes, torch.tensor([[1.0, 1.0, 9.0, 9.0]])))
    boxes = boxes_to_original(boxes, meta["ratio"], meta["pad"], meta["orig_shape"])
    n = len(boxes)
    return {
        "boxes": boxes,
        "scores": torch.rand(n, generator=g),
        "labels": torch.cat((meta["labels"], torch.tensor([0]))),
    }


class TinyModule(L.LightningModule):
    """Returns the callback contract from validation_step / test_step."""

    def __init__(self, num_classes: int = 2, class_names: tuple = ("yellow", "blue")) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.model = TinyDetector(num_classes)

    @property
    def eval_model(self) -> TinyDetector:
        """The model evaluated and timed (YoloZModule's contract; no EMA here)."""
        return self.model

    def _step(self, batch: dict) -> dict:
        preds = [_fake_predictions(m) for m in batch["meta"]]
        target = [{"boxes": m["boxes"], "labels": m["labels"]} for m in batch["meta"]]
        return {"preds": preds, "target": target}

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self._step(batch)

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        return self._step(batch)


@pytest.fixture()
def tiny_module_class() -> type[TinyModule]:
    """`TinyModule`: call it for a fresh module, or subclass it."""
    return TinyModule


@pytest.fixture()
def tiny_loader() -> Callable[..., DataLoader]:
    """``tiny_loader(n=12, batch_size=4)``: a loader of ``n`` 64 px letterboxed images."""
    return _loader


@pytest.fixture()
def fake_predictions() -> Callable[[dict], dict]:
    """``fake_predictions(meta)``: what `TinyModule` predicts for an image."""
    return _fake_predictions
