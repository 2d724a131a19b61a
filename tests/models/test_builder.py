import pytest
import torch
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra

import yoloz
from yoloz.config import read_option
from yoloz.errors import ConfigError
from yoloz.models import build_model, build_model_from_config, component_configs, model_config
from yoloz.models.builder import SCALE_GROUP, scales, size_divisibility
from yoloz.registry import BACKBONES, HEADS, NECKS, RegistryError

YOLOV5_PARAMS = {
    "yolov5_n": 1_872_157,
    "yolov5_s": 7_235_389,
    "yolov5_m": 21_190_557,
    "yolov5_l": 46_563_709,
    "yolov5_x": 86_749_405,
}
SCALES = {
    "n": (0.33, 0.25),
    "s": (0.33, 0.5),
    "m": (0.67, 0.75),
    "l": (1.0, 1.0),
    "x": (1.33, 1.25),
}
YOLOZ_TABLE_1 = {  # neck, anchors per level; all DenseNet with the exclusive P2-P4 layout
    "n": ("fpn", 3),
    "s": ("fpn", 3),
    "m": ("fpn", 5),
    "l": ("fpn", 5),
    "x": ("bifpn", 5),
}


def n_params(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


# The next scale's multiples ("deep"/"wide"); past X the study extrapolates.
NEXT_SCALES = {"n": SCALES["s"], "s": SCALES["m"], "m": SCALES["l"], "l": SCALES["x"]}
NEXT_SCALES["x"] = (1.67, 1.5)


def test_the_scale_table_holds_the_studys_multiples_smallest_first():
    table = scales()
    assert [scale.name for scale in table] == list(SCALES)
    for scale in table:
        assert (scale.depth_multiple, scale.width_multiple) == SCALES[scale.name]
        assert (scale.next_depth_multiple, scale.next_width_multiple) == NEXT_SCALES[scale.name]


@pytest.mark.parametrize("scale", scales(), ids=lambda scale: scale.name)
def test_presets_and_study_multiples_agree_with_the_scale_table(scale):
    for family in ("yolov5", "yoloz"):
        config = model_config(f"{family}_{scale.name}")
        assert (config["depth_multiple"], config["width_multiple"]) == (
            scale.depth_multiple,
            scale.width_multiple,
        )
    deep = read_option("model/multiples", f"deep_{scale.name}")
    wide = read_option("model/multiples", f"wide_{scale.name}")
    assert (deep["depth_multiple"], deep["width_multiple"]) == (
        scale.next_depth_multiple,
        scale.width_multiple,
    )
    assert (wide["depth_multiple"], wide["width_multiple"]) == (
        scale.depth_multiple,
        scale.next_width_multiple,
    )


def test_a_scale_file_with_other_keys_is_an_error(monkeypatch):
    import yoloz.models.builder as builder

    monkeypatch.setattr(builder, "read_option", lambda group, name: {"name": name, "depth": 1})
    with pytest.raises(ConfigError, match=f"{SCALE_GROUP}/n.yaml: needs exactly name, depth"):
        builder._read_scale("n")


def test_presets_are_listed():
    expected = {f"{family}_{s}" for family in ("yolov5", "yoloz") for s in SCALES}
    assert set(yoloz.list_models()) == expected


def test_component_configs_cover_the_registries():
    assert component_configs("backbone") == BACKBONES.names()
    assert component_configs("neck") == NECKS.names()
    assert component_configs("head") == HEADS.names()


@pytest.mark.parametrize("preset", sorted(YOLOV5_PARAMS) + [f"yoloz_{s}" for s in SCALES])
def test_every_preset_composes_and_builds_through_hydra(preset):
    with initialize_config_module("yoloz.conf", version_base=None):
        cfg = compose(config_name=f"model/{preset}")
    assert set(cfg) == {"model"}
    model = build_model_from_config(cfg.model, num_classes=80)
    family, scale = preset.split("_")
    assert (model.config["depth_multiple"], model.config["width_multiple"]) == SCALES[scale]
    assert model.config["name"] == preset
    if family == "yolov5":
        assert n_params(model) == YOLOV5_PARAMS[preset]
        assert model.levels == [3, 4, 5]
        assert model.config["backbone"]["name"] == "cspdarknet"
        assert model.config["neck"]["name"] == "pan"
        assert model.head.anchors.shape == (3, 3, 2)
    else:
        neck, anchors = YOLOZ_TABLE_1[scale]
        assert model.config["backbone"]["name"] == "densenet"
        assert model.config["neck"]["name"] == neck
        assert model.levels == [2, 3, 4]
        assert model.config["unused_levels"] == "drop"  # the paper's layout: no P5 at all
        assert list(model.backbone.out_channels) == [2, 3, 4]
        assert model.size_divisibility == 16
        assert model.config["anchors"] == "auto"
        assert model.head.anchors.shape == (3, anchors, 2)


def test_yolov5_s_with_four_classes():
    assert n_params(yoloz.build_model("yolov5_s", num_classes=4)) == 7_030_417


def test_yolov5_default_anchors():
    model = yoloz.build_model("yolov5_n", num_classes=80)
    expected = [
        [[10, 13], [16, 30], [33, 23]],
        [[30, 61], [62, 45], [59, 119]],
        [[116, 90], [156, 198], [373, 326]],
    ]
    torch.testing.assert_close(model.head.anchors, torch.tensor(expected, dtype=torch.float32))


def test_overrides_swap_components_and_layout():
    model = build_model(
        "yolov5_n",
        num_classes=4,
        backbone="densenet",
        neck={"name": "bifpn", "repeats": 2},
        levels=[2, 3, 4, 5],
        anchors_per_level=5,
    )
    assert model.config["backbone"] == {"name": "densenet", "weights": None}
    assert model.config["neck"] == {"name": "bifpn", "repeats": 2}
    assert len(model.neck.layers) == 2
    assert model.levels == [2, 3, 4, 5]
    assert model.head.anchors.shape == (4, 5, 2)
    wider = build_model("yolov5_n", num_classes=4, depth_multiple=0.67, width_multiple=0.5)
    assert wider.backbone.out_channels[5] == 512


@pytest.mark.parametrize("backbone", BACKBONES.names())
def test_unused_levels_drop_computes_no_map_above_the_detection_levels(backbone):
    kept = build_model("yolov5_n", num_classes=4, backbone=backbone, levels=[2, 3, 4])
    dropped = build_model(
        "yolov5_n", num_classes=4, backbone=backbone, levels=[2, 3, 4], unused_levels="drop"
    )
    assert list(kept.backbone.out_channels) == [2, 3, 4, 5] and kept.size_divisibility == 32
    assert list(dropped.backbone.out_channels) == [2, 3, 4] and dropped.size_divisibility == 16
    assert size_divisibility(dropped.config) == 16 and size_divisibility(kept.config) == 32
    assert n_params(dropped) < n_params(kept)
    with torch.no_grad():
        outputs = dropped.train()(torch.rand(1, 3, 48, 80))  # raw maps [B, A, H, W, 5 + nc]
    assert [tuple(o.shape[2:4]) for o in outputs] == [(12, 20), (6, 10), (3, 5)]
    same = build_model("yolov5_n", num_classes=4, backbone=backbone, unused_levels="drop")
    assert n_params(same) == n_params(build_model("yolov5_n", num_classes=4, backbone=backbone))


def test_unused_levels_other_values_name_the_choices():
    with pytest.raises(ConfigError, match="unused_levels must be one of keep, drop"):
        build_model("yolov5_n", num_classes=4, levels=[2, 3, 4], unused_levels="skip")


def test_override_options_without_a_name_merge_into_the_preset():
    config = model_config("yoloz_x", neck={"repeats": 3})
    assert config["neck"] == {"name": "bifpn", "repeats": 3}


def test_unknown_preset_and_override_name_the_choices():
    with pytest.raises(ConfigError, match="Did you mean 'yolov5_s'.*Presets: yolov5_l"):
        build_model("yolov5s", num_classes=1)
    with pytest.raises(ConfigError, match="valid: backbone, neck, head, depth_multiple"):
        build_model("yolov5_n", num_classes=1, neckk="fpn")
    with pytest.raises(RegistryError, match="Registered: cspdarknet, densenet, resnet50"):
        build_model("yolov5_n", num_classes=1, backbone="efficientnet")
    with pytest.raises(ConfigError, match="within 2..5"):
        build_model("yolov5_n", num_classes=1, levels=[1, 2, 3])
    with pytest.raises(ConfigError, match="anchors_per_level"):
        build_model("yolov5_n", num_classes=1, anchors_per_level=0)


def test_build_model_inside_a_running_hydra_app_restores_it():
    with initialize_config_module("yoloz.conf", version_base=None):
        running = GlobalHydra.instance().hydra
        build_model("yolov5_n", num_classes=1)
        assert GlobalHydra.instance().hydra is running
        assert set(compose(config_name="model/yoloz_n")) == {"model"}
    assert not GlobalHydra.instance().is_initialized()
