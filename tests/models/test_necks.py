import pytest
import torch

from yoloz.errors import ConfigError
from yoloz.models.necks.bifpn import BiFPN, WeightedFusion
from yoloz.registry import NECKS

CHANNELS = {2: 32, 3: 64, 4: 128, 5: 256}
LEVEL_SETS = [[3, 4, 5], [2, 3, 4, 5], [2, 3, 4], [4, 5]]


def backbone_maps(size: int = 64) -> dict[int, torch.Tensor]:
    return {level: torch.rand(1, c, size >> level, size >> level) for level, c in CHANNELS.items()}


@pytest.mark.parametrize("levels", LEVEL_SETS, ids=str)
@pytest.mark.parametrize("name", NECKS.names())
def test_neck_outputs_levels_and_uses_every_parameter(name, levels):
    neck = NECKS.build(name, in_channels=CHANNELS, levels=levels, depth_multiple=0.33)
    assert list(neck.out_channels) == levels
    outputs = neck(backbone_maps())
    assert list(outputs) == levels
    for level, output in outputs.items():
        assert output.shape == (1, neck.out_channels[level], 64 >> level, 64 >> level)
    sum(o.mean() for o in outputs.values()).backward()
    assert [n for n, p in neck.named_parameters() if p.grad is None] == []


@pytest.mark.parametrize("name", NECKS.names())
def test_neck_needs_backbone_levels_down_to_the_lowest(name):
    with pytest.raises(ConfigError, match=r"needs backbone levels \[2, 3, 4, 5\]"):
        NECKS.build(name, in_channels={3: 8, 4: 16, 5: 32}, levels=[2, 3, 4])
    with pytest.raises(ConfigError, match=r"needs backbone levels \[2, 3, 4\]"):
        NECKS.build(name, in_channels={2: 4, 3: 8}, levels=[2, 3, 4])


@pytest.mark.parametrize("levels", [[1, 2, 3], [3, 5], [5], [4, 3], [3, 4, 5, 6]], ids=str)
def test_invalid_levels_name_the_valid_choices(levels):
    with pytest.raises(ConfigError, match=r"valid examples: \[3, 4, 5\]"):
        NECKS.build("pan", in_channels=CHANNELS, levels=levels)


def test_exclusive_layout_has_no_p5_output_but_reads_p5():
    pan = NECKS.build("pan", in_channels=CHANNELS, levels=[2, 3, 4])
    assert "p5" in pan.lateral and "p5" not in pan.bottom_up
    maps = backbone_maps()
    base = pan(maps)
    maps[5] = maps[5] + 1.0
    assert not torch.allclose(pan(maps)[2], base[2])


@pytest.mark.parametrize("name", NECKS.names())
def test_exclusive_layout_without_p5_starts_the_top_down_path_at_p4(name):
    channels = {level: c for level, c in CHANNELS.items() if level <= 4}
    neck = NECKS.build(name, in_channels=channels, levels=[2, 3, 4], depth_multiple=0.33)
    assert neck.in_levels == [2, 3, 4]
    maps = {level: m for level, m in backbone_maps().items() if level <= 4}
    outputs = neck(maps)
    assert [tuple(o.shape[2:]) for o in outputs.values()] == [(16, 16), (8, 8), (4, 4)]
    kept = NECKS.build(name, in_channels=CHANNELS, levels=[2, 3, 4], depth_multiple=0.33)
    assert sum(p.numel() for p in neck.parameters()) < sum(p.numel() for p in kept.parameters())


def test_weighted_fusion_is_non_negative_and_normalised():
    fusion = WeightedFusion(3)
    with torch.no_grad():
        fusion.weight.copy_(torch.tensor([2.0, -1.0, 2.0]))
    a, b, c = (
        torch.full((1, 1, 2, 2), 1.0),
        torch.full((1, 1, 2, 2), 100.0),
        torch.full((1, 1, 2, 2), 3.0),
    )
    torch.testing.assert_close(fusion((a, b, c)), torch.full((1, 1, 2, 2), 8.0 / (4.0 + 1e-4)))


def test_bifpn_repeats_stack_and_reject_zero():
    single = BiFPN(CHANNELS, [2, 3, 4], 0.33, repeats=1)
    double = BiFPN(CHANNELS, [2, 3, 4], 0.33, repeats=2)
    assert len(double.layers) == 2
    assert "p5" in double.layers[0].bu_node and "p5" not in double.layers[1].bu_node
    assert sum(p.numel() for p in double.parameters()) > sum(p.numel() for p in single.parameters())
    outputs = double(backbone_maps())
    sum(o.mean() for o in outputs.values()).backward()
    assert all(p.grad is not None for p in double.parameters())
    with pytest.raises(ConfigError, match="repeats"):
        BiFPN(CHANNELS, [3, 4, 5], repeats=0)
