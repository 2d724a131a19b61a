from dataclasses import replace
from pathlib import Path

import pytest

from yoloz.report import collect, variants


def test_scale_and_modifiers(model_cfg):
    scale_of = variants.scale_of
    assert scale_of(model_cfg("s")) == ("s", [])
    assert scale_of(model_cfg("s", depth=0.67)) == ("s", ["deep"])
    assert scale_of(model_cfg("m", width=1.0)) == ("m", ["wide"])
    assert scale_of(model_cfg("m", depth=1.0)) == ("m", ["deep"])
    assert scale_of(model_cfg("x", depth=1.67)) == ("x", ["deep"])
    assert scale_of(model_cfg("x", width=1.50)) == ("x", ["wide"])
    assert scale_of(model_cfg("x", depth=1.67, width=1.5)) == ("x", ["deep", "wide"])
    # N and S share depth 0.33: a "deep" N model is the N baseline.
    assert scale_of(model_cfg("n", depth=0.33)) == ("n", [])
    assert scale_of(model_cfg("n", width=0.5)) == ("n", ["wide"])
    assert scale_of(model_cfg("l", name="custom", depth=1.33)) == ("l", ["deep"])
    assert scale_of(model_cfg("l", name="custom")) == ("l", [])
    assert scale_of(model_cfg("s", depth=0.5)) == ("s", ["d0.5", "w0.5"])
    assert scale_of(model_cfg("s", name="custom", depth=0.5)) == ("?", ["d0.5", "w0.5"])


def name(cfg: dict) -> str:
    scale, mods = variants.scale_of(cfg)
    return variants.variant_of(cfg, scale, mods)


def test_component_names(model_cfg):
    assert name(model_cfg("s")) == "yolov5"
    assert name(model_cfg("s", backbone="densenet", neck="bifpn")) == "densenet+bifpn"
    assert name(model_cfg("s", levels=(2, 3, 4, 5))) == "xs_incl"
    assert name(model_cfg("s", levels=(3, 4), unused_levels="keep")) == "P34"
    assert name(model_cfg("m", depth=1.0)) == "deep"
    assert name(model_cfg("x", width=1.5, neck="fpn")) == "fpn+wide"


def test_anchor_names(model_cfg):
    # YOLOv5's default anchors on its own layout: the baseline; fitted to the data: 3a.
    assert name(model_cfg("s", anchor_mode="default")) == "yolov5"
    assert name(model_cfg("s", anchor_mode="auto")) == "3a"
    assert name(model_cfg("s", anchors=5, anchor_mode="auto")) == "5a"
    assert name(model_cfg("s", anchors=5, anchor_mode="default")) == "5a"
    # Off the P3-P5 layout anchors are always fitted: the mode is not named.
    assert name(model_cfg("s", levels=(2, 3, 4), anchor_mode="auto")) == "xs_excl"
    assert name(model_cfg("s", levels=(2, 3, 4), anchor_mode="default")) == "xs_excl"
    assert name(model_cfg("s", levels=(2, 3, 4), anchors=5, anchor_mode="auto")) == "xs_excl+5a"
    keep = model_cfg("s", levels=(2, 3, 4), anchor_mode="auto", unused_levels="keep")
    assert name(keep) == "xs_excl_keepP5"
    assert name({k: v for k, v in keep.items() if k != "unused_levels"}) == "xs_excl_keepP5"
    assert name(model_cfg("s", levels=(3, 4), unused_levels="drop")) == "P34_drop"
    assert name(model_cfg("s", levels=(3, 4), unused_levels="keep")) == "P34"
    assert name(model_cfg("s", unused_levels="drop")) == "yolov5"  # nothing above P5
    explicit = [[[10, 13], [16, 30], [33, 23]]] * 3
    assert name(model_cfg("s", anchor_mode=explicit)) == "custom_anchors"
    signature = variants.component_signature(model_cfg("s", anchor_mode="auto"))
    assert signature.anchor_mode == "auto" and signature != variants.BASELINE_SIGNATURE


def test_preset_family_needs_its_anchor_mode():
    from yoloz.models import model_config

    preset = model_config("yoloz_s")
    assert preset["anchors"] == "auto"
    assert name(preset) == "yoloz"
    assert name({**preset, "depth_multiple": 0.67}) == "yoloz+deep"
    # The preset with YOLOv5's anchor list is no longer the preset.
    explicit = [[[10, 13], [16, 30], [33, 23]]] * 3
    assert name({**preset, "anchors": explicit}) == "densenet+fpn+xs_excl+custom_anchors"
    assert name({**model_config("yoloz_m"), "neck": {"name": "bifpn"}}) == (
        "densenet+bifpn+xs_excl+5a"
    )
    assert name(model_config("yolov5_n")) == "yolov5"


def _runs(items, model_cfg) -> list[collect.Run]:
    return [
        collect.Run(path=Path(f"r{i}"), name=f"r{i}", model=model, config={}, lr0=lr)
        for i, (model, lr) in enumerate(items)
    ]


def test_lr_is_named_against_the_baseline_of_its_scale(model_cfg):
    base_s, base_m, fpn_s = model_cfg("s"), model_cfg("m"), model_cfg("s", neck="fpn")
    runs = _runs(
        [
            (base_s, 0.01),
            (base_s, 0.01),
            (base_s, 0.02),  # a baseline run at twice the reference
            (base_s, 0.005),
            (fpn_s, 0.01),
            (fpn_s, 0.02),
            (base_m, 0.004),  # M has its own reference
            (model_cfg("m", anchor_mode="auto"), 0.008),
            (base_m, None),  # no hyp in the config: no lr part
        ],
        model_cfg,
    )
    named = [run.variant for run in variants.name_runs(runs)]
    assert named == [
        "yolov5",
        "yolov5",
        "lr×2",
        "lr×0.5",
        "fpn",
        "fpn+lr×2",
        "yolov5",
        "3a+lr×2",
        "yolov5",
    ]


def test_reference_lr0_ties_and_missing_baseline():
    ref = variants.reference_lr0
    assert ref([("yolov5", 0.01), ("yolov5", 0.02), ("fpn", 0.02)]) == 0.02
    assert ref([("yolov5", 0.01), ("yolov5", 0.02)]) == 0.01
    assert ref([("fpn", 0.002), ("bifpn", 0.002), ("deep", 0.004)]) == 0.002
    assert ref([("fpn", None)]) is None
    assert variants.lr_part(0.006, 0.002) == "lr×3"
    assert variants.lr_part(0.002, 0.002) is None


def test_label_key_overrides_names_and_lr(model_cfg):
    runs = _runs([(model_cfg("s"), 0.01), (model_cfg("s"), 0.02)], model_cfg)
    runs = [replace(runs[0], config={"tags": ["a", "b"]}), runs[1]]
    named = variants.name_runs(runs, label_key="tags")
    assert [r.variant for r in named] == ["a+b", "yolov5"]  # the labelled run sets no reference
    assert [r.scale for r in named] == ["s", "s"]


@pytest.mark.parametrize("scale", ["n", "s", "m", "l", "x"])
def test_every_preset_names_its_family(scale):
    from yoloz.models import model_config

    assert variants.scale_of(model_config(f"yoloz_{scale}")) == (scale, [])
    assert name(model_config(f"yoloz_{scale}")) == "yoloz"
    assert name(model_config(f"yolov5_{scale}")) == "yolov5"


@pytest.mark.parametrize(
    ("variant", "scale", "expected"),
    [
        ("yolov5", "s", "baseline"),
        ("yoloz", "s", "recipe"),
        ("yoloz+deep", "s", "no"),
        ("densenet", "n", "yes"),
        ("fpn", "s", "yes"),
        ("fpn", "x", "no"),
        ("bifpn", "x", "yes"),
        ("bifpn", "s", "no"),
        ("xs_excl", "m", "yes"),
        ("xs_excl_keepP5", "m", "no"),
        ("xs_incl", "m", "no"),
        ("3a", "s", "yes"),
        ("5a", "s", "no"),
        ("5a", "l", "yes"),
        ("resnet50", "s", "no"),
        ("densenet+fpn", "s", "yes"),
        ("deep", "s", "no"),
        ("lr×2", "s", "no"),
    ],
)
def test_recipe_membership_follows_the_yoloz_presets(variant, scale, expected):
    from yoloz.report.variants import recipe_membership

    assert recipe_membership(variant, scale) == expected


def test_the_scales_are_the_scale_table_in_order():
    from yoloz.models.builder import scales

    assert list(variants.SCALES) == ["n", "s", "m", "l", "x"]
    for scale in scales():
        assert variants.SCALES[scale.name] == (scale.depth_multiple, scale.width_multiple)
        assert variants.NEXT_MULTIPLES[scale.name] == (
            scale.next_depth_multiple,
            scale.next_width_multiple,
        )
    assert variants.NEXT_MULTIPLES["s"] == variants.SCALES["m"]  # "deep"/"wide": the next scale's
    assert [variants.scale_order(s) for s in ("n", "x", "?")] == [0, 4, 5]
