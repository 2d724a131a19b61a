import pytest
import torch
from torch import nn

from yoloz.errors import ConfigError
from yoloz.models.blocks import (
    C3,
    SPPF,
    Bottleneck,
    Conv,
    activation,
    make_divisible,
    scale_depth,
    scale_width,
)
from yoloz.models.detector import Detector


def test_scaling_rules_follow_yolov5():
    assert make_divisible(64 * 0.25) == 16
    assert scale_width(1024, 0.25) == 256
    assert scale_width(1024, 0.75) == 768
    assert scale_width(64, 1.25) == 80
    assert scale_width(36, 1.0) == 40
    assert [scale_depth(n, 0.33) for n in (3, 6, 9)] == [1, 2, 3]
    assert [scale_depth(n, 1.33) for n in (3, 6, 9)] == [4, 8, 12]
    assert scale_depth(1, 0.33) == 1


def test_conv_uses_yolov5_batchnorm_and_silu():
    conv = Conv(3, 8, 3, 2)
    assert conv.conv.bias is None
    assert conv.bn.eps == pytest.approx(1e-3)
    assert conv.bn.momentum == pytest.approx(0.03)
    assert isinstance(conv.act, nn.SiLU)
    assert conv(torch.rand(2, 3, 16, 16)).shape == (2, 8, 8, 8)


def test_unknown_activation_names_valid_ones():
    with pytest.raises(ConfigError, match="silu, relu, none"):
        activation("gelu")


def test_block_shapes():
    x = torch.rand(1, 16, 8, 8)
    assert Bottleneck(16, 16)(x).shape == (1, 16, 8, 8)
    assert C3(16, 32, n=2)(x).shape == (1, 32, 8, 8)
    assert SPPF(16, 24)(x).shape == (1, 24, 8, 8)


def test_bottleneck_residual_only_when_shapes_match():
    assert Bottleneck(16, 16).add
    assert not Bottleneck(16, 32).add
    assert not Bottleneck(16, 16, shortcut=False).add


def test_c3_parameter_count_matches_yolov5_layout():
    # cv1, cv2: 64->32 (1x1), cv3: 64->64, one bottleneck 32->32 (1x1) + 32->32 (3x3).
    expected = 2 * (64 * 32 + 64) + (64 * 64 + 128) + (32 * 32 + 64) + (32 * 32 * 9 + 64)
    assert sum(p.numel() for p in C3(64, 64, 1).parameters()) == expected


def test_sppf_equals_spp_with_kernels_5_9_13():
    torch.manual_seed(0)
    sppf = SPPF(8, 8).eval()
    x = torch.rand(1, 8, 16, 16)
    y = sppf.cv1(x)
    pools = [nn.functional.max_pool2d(y, k, 1, k // 2) for k in (5, 9, 13)]
    expected = sppf.cv2(torch.cat([y, *pools], dim=1))
    torch.testing.assert_close(sppf(x), expected)


def test_conv_fuse_matches_batchnorm_in_eval():
    torch.manual_seed(0)
    conv = Conv(4, 6, 3)
    conv.bn.running_mean.uniform_(-1, 1)
    conv.bn.running_var.uniform_(0.5, 2)
    conv.bn.weight.data.uniform_(0.5, 1.5)
    conv.eval()
    x = torch.rand(2, 4, 8, 8)
    expected = conv(x)
    conv.fuse()
    assert isinstance(conv.bn, nn.Identity)
    assert conv.conv.bias is not None
    torch.testing.assert_close(conv(x), expected, rtol=1e-5, atol=1e-6)


def test_detector_fuse_folds_every_batchnorm(n_config):
    from yoloz.models import build_model_from_config

    for backbone in ("cspdarknet", "resnet50", "densenet"):
        model = build_model_from_config(n_config(backbone), 2)
        assert isinstance(model, Detector)
        model.fuse()
        assert not any(isinstance(m, nn.BatchNorm2d) for m in model.modules())
