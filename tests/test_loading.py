from pathlib import Path

import pytest
import torch

from yoloz.errors import CheckpointError, ConfigError
from yoloz.loading import load_for_inference, load_module, resolve_device


def save_module_checkpoint(path: Path, seed: int = 0) -> "torch.nn.Module":
    """Saves a fresh yolov5_n module whose EMA differs from its raw weights; returns it."""
    import lightning as L

    from yoloz.models import model_config
    from yoloz.module import YoloZModule

    torch.manual_seed(seed)
    module = YoloZModule(
        model=model_config("yolov5_n"),
        num_classes=2,
        class_names=["a", "b"],
        hyp={"lr0": 0.01, "lrf": 0.01},
        img_size=64,
    )
    with torch.no_grad():
        for p in module.ema.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return module


def test_resolve_device():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(None).type in ("cpu", "cuda")
    if not torch.cuda.is_available():
        assert resolve_device("auto") == torch.device("cpu")
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve_device("gpu")
    with pytest.raises(ConfigError, match="unknown device"):
        resolve_device("toaster")
    with pytest.raises(ConfigError, match="unsupported device"):
        resolve_device("meta")


def test_load_module_rejects_what_is_no_yoloz_checkpoint(tmp_path):
    """The checks of `yoloz.checkpoint.load_checkpoint_file` (tested there) apply here too."""
    with pytest.raises(CheckpointError, match="not found"):
        load_module(tmp_path / "none.ckpt")
    with pytest.raises(CheckpointError, match="is a folder"):
        load_module(tmp_path)
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="not a PyTorch zip archive"):
        load_module(empty)
    weights = tmp_path / "weights.pt"
    torch.save({"x": torch.zeros(3)}, weights)
    with pytest.raises(CheckpointError, match="not a Lightning checkpoint"):
        load_module(weights)


def test_load_for_inference_uses_fused_ema(tmp_path):
    path = tmp_path / "m.ckpt"
    module = save_module_checkpoint(path)
    loaded, model = load_for_inference(path, "cpu")
    assert loaded.hparams.class_names == ["a", "b"] and loaded.hparams.img_size == 64
    assert not model.training
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules())  # fused
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        expected = module.ema.eval()(x)
        raw = module.model.eval()(x)
        got = model(x)
    assert torch.allclose(got, expected, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(got, raw, rtol=1e-4, atol=1e-4)
