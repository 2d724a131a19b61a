import pytest
import torch

import yoloz
from yoloz.models import build_model_from_config
from yoloz.models.summary import count_gflops


def test_yolov5_s_gflops_at_640_match_the_published_value():
    model = yoloz.build_model("yolov5_s", num_classes=80)
    summary = yoloz.model_summary(model, img_size=640)
    assert summary["gflops"] == pytest.approx(16.5, rel=0.03)
    assert summary["params"] == summary["trainable_params"] == 7_235_389
    assert summary["layers"] == sum(1 for _ in model.modules())
    assert sum(summary["components"].values()) == summary["params"]
    assert model.training  # the mode is restored


def test_gflops_scale_with_pixels_and_fusing_keeps_conv_flops(n_config):
    model = build_model_from_config(n_config(), num_classes=2).eval()
    small = count_gflops(model, 64)
    assert count_gflops(model, (128, 64)) == pytest.approx(2 * small, rel=1e-6)
    assert count_gflops(model, 128) == pytest.approx(4 * small, rel=1e-6)
    fused = count_gflops(model.fuse(), 64)
    assert fused == pytest.approx(small, rel=1e-6)


def test_gflops_count_two_flops_per_multiply_accumulate():
    conv = torch.nn.Conv2d(3, 4, 3, padding=1, bias=False)
    assert count_gflops(conv, 8) * 1e9 == 2 * 3 * 4 * 9 * 8 * 8
