"""Same config and seed, same run: bit-identical gradients, weights and metrics on the CPU."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from omegaconf import open_dict

from yoloz.config import compose
from yoloz.loss import YoloLoss
from yoloz.models import build_model
from yoloz.schema import hyp_defaults
from yoloz.tasks.build import build_trainer

#: A study-sized training step (16 images of synthetic cones at 256 px after mosaic).
STUDY_STEP = [
    "experiment=none",
    "model=yolov5_n",
    "img_size=256",
    "batch_size=16",
    "nominal_batch_size=16",
    "workers=0",
    "data.persistent_workers=false",
    "data.synthetic.num_images=80",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=3",
    "trainer.limit_val_batches=1",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
    "module.anchor_generations=20",
    "logger=none",
    "test_after_fit=false",
]


@pytest.fixture
def restore_determinism() -> Iterator[None]:
    before = torch.are_deterministic_algorithms_enabled()
    yield
    torch.use_deterministic_algorithms(before)


def crowded_targets(num_images: int = 2, num_targets: int = 6000) -> torch.Tensor:
    """Thousands of targets in one grid cell: the loss's backward then adds their gradients
    into the same elements, above torch's parallel grain size (as dense far-away cones do)."""
    g = torch.Generator().manual_seed(0)
    t = torch.zeros(num_targets, 6)
    t[:, 0] = torch.arange(num_targets) % num_images
    t[:, 1] = torch.randint(0, 4, (num_targets,), generator=g)
    t[:, 2:4] = 0.5 + torch.rand(num_targets, 2, generator=g) * 0.01
    t[:, 4:6] = torch.tensor([0.04, 0.06]) * (1 + 0.05 * torch.rand(num_targets, 2, generator=g))
    return t


def loss_gradients(repeats: int) -> list[torch.Tensor]:
    model = build_model("yolov5_n", 4)
    anchors, strides = model.head.anchors.clone(), list(model.strides)
    loss_fn = YoloLoss.from_hyp(hyp_defaults(), 4, anchors, strides, 256)
    g = torch.Generator().manual_seed(1)
    preds = [torch.randn(2, 3, s, s, 9, generator=g) for s in (32, 16, 8)]
    targets = crowded_targets()
    grads = []
    for _ in range(repeats):
        leaves = [p.clone().requires_grad_(True) for p in preds]
        loss, _ = loss_fn(leaves, targets)
        loss.backward()
        grads.append(torch.cat([p.grad.flatten() for p in leaves]))
    return grads


def test_the_cpu_default_config_makes_the_loss_backward_bit_identical(restore_determinism):
    if torch.cuda.is_available():
        pytest.skip("the default is for a machine without a GPU")
    torch.use_deterministic_algorithms(False)
    torch.set_num_threads(2)
    cfg = compose("train", STUDY_STEP)
    assert cfg.trainer.deterministic is True
    assert compose("train", ["trainer=cpu"]).trainer.deterministic is True
    with open_dict(cfg):
        cfg.paths.output_dir = "unused"
    build_trainer(cfg, [], [])  # what yoloz-train does: the Trainer applies the setting
    assert torch.are_deterministic_algorithms_enabled()
    first, *rest = loss_gradients(repeats=6)
    assert all(torch.equal(first, other) for other in rest)


@pytest.mark.slow
def test_two_runs_of_a_seed_are_bit_identical(tmp_path, restore_determinism):
    """End to end through the command's composition: two 3-step runs, equal weights."""
    from yoloz.tasks.api import train_from_overrides

    torch.set_num_threads(2)

    def trained_weights(run_dir: Path) -> dict[str, torch.Tensor]:
        train_from_overrides([*STUDY_STEP, "trainer.accelerator=cpu"], output_dir=run_dir)
        ckpt = torch.load(run_dir / "last.ckpt", map_location="cpu", weights_only=True)
        return ckpt["state_dict"]

    first, again = trained_weights(tmp_path / "a"), trained_weights(tmp_path / "b")
    assert first.keys() == again.keys()
    assert [k for k in first if not torch.equal(first[k], again[k])] == []
