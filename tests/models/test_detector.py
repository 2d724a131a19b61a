import copy
import itertools

import pytest
import torch

from yoloz.errors import ConfigError
from yoloz.models import build_model_from_config, size_divisibility
from yoloz.models.detector import size_divisibility_of
from yoloz.registry import BACKBONES, HEADS, NECKS, RegistryError

LEVEL_SETS = [[3, 4, 5], [2, 3, 4, 5], [2, 3, 4]]
COMBINATIONS = list(
    itertools.product(BACKBONES.names(), NECKS.names(), HEADS.names(), LEVEL_SETS, [3, 5])
)


@pytest.mark.parametrize(
    ("backbone", "neck", "head", "levels", "anchors"),
    COMBINATIONS,
    ids=["-".join(map(str, c)).replace(" ", "") for c in COMBINATIONS],
)
def test_every_combination_trains_and_decodes(
    backbone, neck, head, levels, anchors, n_config, parameters_without_grad
):
    cfg = n_config(backbone, neck, levels, anchors, head={"name": head})
    model = build_model_from_config(cfg, num_classes=2)
    model.train()
    raw = model(torch.rand(1, 3, 128, 128))
    assert [tuple(r.shape) for r in raw] == [
        (1, anchors, 128 >> level, 128 >> level, 7) for level in levels
    ]
    sum(r.sigmoid().mean() for r in raw).backward()
    assert parameters_without_grad(model) == []
    decoded = model.head.decode([r.detach() for r in raw])
    expected = sum(anchors * (128 >> level) ** 2 for level in levels)
    assert decoded.shape == (1, expected, 7)


def test_model_attributes_and_modes(n_config):
    model = build_model_from_config(n_config(levels=[2, 3, 4]), num_classes=3)
    assert model.levels == [2, 3, 4]
    assert model.strides == [4, 8, 16]
    assert model.num_classes == 3
    assert model.config["levels"] == [2, 3, 4]
    model.eval()
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        decoded = model(x)
        raw = model.forward_raw(x)
    assert decoded.shape == (2, 3 * (16 * 24 + 8 * 12 + 4 * 6), 8)
    torch.testing.assert_close(model.head.decode(raw), decoded)


@pytest.mark.parametrize("backbone", BACKBONES.names())
def test_fused_model_matches_unfused(backbone, n_config, randomize_batchnorm):
    model = build_model_from_config(n_config(backbone, levels=[2, 3, 4, 5]), num_classes=4)
    randomize_batchnorm(model)
    model.eval()
    x = torch.rand(1, 3, 128, 96)
    with torch.no_grad():
        expected = model(x)
        fused = copy.deepcopy(model).fuse()(x)
    torch.testing.assert_close(fused, expected, rtol=1e-5, atol=1e-4)


def test_set_anchors_updates_buffer_and_config(n_config):
    model = build_model_from_config(n_config(anchors_per_level=5), num_classes=1)
    assert model.config["anchors"] == "auto"
    new = torch.arange(1, 31, dtype=torch.float32).view(3, 5, 2)
    model.set_anchors(new)
    torch.testing.assert_close(model.head.anchors, new)
    torch.testing.assert_close(model.state_dict()["head.anchors"], new)
    assert model.config["anchors"] == new.tolist()
    rebuilt = build_model_from_config(model.config, num_classes=1)
    torch.testing.assert_close(rebuilt.head.anchors, new)


def test_input_size_must_be_a_multiple_of_32(n_config):
    model = build_model_from_config(n_config(), num_classes=1)
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.rand(1, 3, 100, 128))
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        model(torch.rand(3, 64, 64))


@pytest.mark.parametrize("levels", LEVEL_SETS)
def test_size_divisibility_is_the_stride_of_the_deepest_backbone_map(levels, n_config):
    cfg = n_config(levels=levels)
    model = build_model_from_config(cfg, num_classes=1).eval()
    # The backbone always runs up to P5 (SPPF there), also when the head stops at P4.
    assert model.size_divisibility == 32
    assert size_divisibility(cfg) == size_divisibility(model.config) == model.size_divisibility
    with torch.no_grad():
        assert model(torch.rand(1, 3, 3 * 32, 2 * 32)).ndim == 3
    with pytest.raises(ValueError, match=f"multiples of {model.size_divisibility}"):
        model(torch.rand(1, 3, 48, 64))


def test_a_model_without_a_p5_head_still_needs_multiples_of_32(n_config):
    model = build_model_from_config(n_config(levels=[2, 3, 4]), num_classes=1).eval()
    assert max(model.strides) == 16 and model.size_divisibility == 32
    with torch.no_grad(), pytest.raises(RuntimeError, match="Sizes of tensors must match"):
        model.head(model.neck(model.backbone(torch.rand(1, 3, 48, 48))))  # a multiple of 16


def test_one_formula_gives_the_multiple_of_the_deepest_map():
    assert size_divisibility_of([2, 3, 4, 5]) == size_divisibility_of([5, 3]) == 32
    assert size_divisibility_of([3, 4]) == 16  # a network whose deepest map is P4


def test_size_divisibility_of_a_config_before_any_model():
    assert size_divisibility() == size_divisibility({"levels": [3, 4, 5]}) == 32
    with pytest.raises(ConfigError, match="contiguous"):
        size_divisibility({"levels": [3, 5]})
    with pytest.raises(ConfigError, match="must be a mapping"):
        size_divisibility(["levels"])


def test_unknown_component_names_list_the_registered_ones(n_config):
    with pytest.raises(RegistryError, match="Did you mean 'densenet'.*cspdarknet, densenet"):
        build_model_from_config(n_config("densnet"), num_classes=1)
    with pytest.raises(RegistryError, match="bifpn, fpn, pan"):
        build_model_from_config(n_config(neck="panet"), num_classes=1)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"levels": [1, 2, 3]}, r"within 2\.\.5.*valid examples"),
        ({"levels": [3, 5]}, "contiguous"),
        ({"anchors_per_level": 0}, "integer >= 1"),
        ({"anchors": "kmeans"}, "'default', 'auto'"),
        ({"depth_multiple": 0}, "positive"),
        ({"backbone": {"name": "cspdarknet", "channels": 3}}, "options: weights"),
        ({"neck": {"name": "pan", "levels": [3, 4, 5]}}, "derived from the model config"),
        ({"colour": "red"}, "valid keys: name, depth_multiple"),
        ({"head": None}, "head: {name: ...} naming one of detect"),
    ],
)
def test_bad_configs_say_what_is_valid(change, message, n_config):
    with pytest.raises(ConfigError, match=message):
        build_model_from_config({**n_config(), **change}, num_classes=1)


def test_num_classes_must_be_positive(n_config):
    with pytest.raises(ConfigError, match="num_classes"):
        build_model_from_config(n_config(), num_classes=0)
