"""``module.freeze`` (YOLOv5's ``--freeze``): what it names, its errors, a frozen fit."""

from __future__ import annotations

import lightning as L
import pytest
import torch

from yoloz.config import compose
from yoloz.errors import ConfigError
from yoloz.models import build_model_from_config, model_config
from yoloz.module import YoloZModule
from yoloz.optim import backbone_units, freeze_parameters, freeze_prefixes
from yoloz.plain import to_plain
from yoloz.provenance import training_fingerprint

CSP_UNITS = [
    "backbone.stem",
    "backbone.stages.p2",
    "backbone.stages.p3",
    "backbone.stages.p4",
    "backbone.stages.p5",
]


def detector(name: str = "yolov5_n") -> torch.nn.Module:
    return build_model_from_config(model_config(name), 4)


def names_under(model: torch.nn.Module, *parts: str) -> list[str]:
    return [n for n, _ in model.named_parameters() if n.split(".")[0] in parts]


# ------------------------------------------------------------------------------ the spec


def test_a_number_counts_backbone_units_in_forward_order():
    model = detector()
    assert backbone_units(model) == CSP_UNITS
    assert freeze_prefixes(model, 2) == CSP_UNITS[:2]
    # DenseNet registers its blocks before its transitions; its forward alternates them
    dense = detector("yoloz_n")
    assert freeze_prefixes(dense, 3) == [
        "backbone.stem",
        "backbone.blocks.0",
        "backbone.transitions.0",
    ]


def test_listing_the_units_leaves_the_model_as_it_was():
    model = detector()
    model.train()
    model.backbone.stem.eval()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    backbone_units(model)
    assert model.training and not model.backbone.stem.training
    assert model.backbone.stages.training
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())


def test_all_backbone_units_are_the_backbone():
    by_count, by_name = detector(), detector()
    frozen = freeze_parameters(by_count, freeze_prefixes(by_count, len(CSP_UNITS)))
    assert frozen == freeze_parameters(by_name, freeze_prefixes(by_name, "backbone"))
    assert frozen == names_under(by_name, "backbone")
    assert all(not p.requires_grad for p in by_name.backbone.parameters())
    assert all(p.requires_grad for p in [*by_name.neck.parameters(), *by_name.head.parameters()])


def test_parts_join_with_plus_and_lists_name_modules():
    model = detector()
    frozen = freeze_parameters(model, freeze_prefixes(model, "backbone+neck"))
    assert frozen == names_under(model, "backbone", "neck")
    assert all(p.requires_grad for p in model.head.parameters())
    model = detector()
    frozen = freeze_parameters(model, freeze_prefixes(model, CSP_UNITS[:2]))
    assert frozen and all(n.startswith(("backbone.stem.", "backbone.stages.p2.")) for n in frozen)
    assert all(p.requires_grad for p in model.backbone.stages.p3.parameters())


@pytest.mark.parametrize("spec", [None, 0, False, []])
def test_off_freezes_nothing(spec):
    model = detector()
    assert freeze_parameters(model, freeze_prefixes(model, spec)) == []
    assert all(p.requires_grad for p in model.parameters())


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("backbone.stage", "module.freeze: 'backbone.stage' names no module with parameters; "),
        (
            "neck.up",
            "module.freeze: 'neck.up' names no module with parameters",
        ),  # upsampling: no weights
        ("backbone+", "module.freeze: '' names no module with parameters"),
        (6, "module.freeze=6: the backbone has 5 units (backbone.stem, backbone.stages.p2,"),
        (True, "module.freeze=True: give a number of backbone units, backbone, backbone+neck"),
        (-1, "module.freeze=-1: give a number of backbone units"),
        (2.5, "module.freeze=2.5: expected null, a number, a string or a list"),
        ("backbone+neck+head", "module.freeze=backbone+neck+head freezes every parameter"),
    ],
)
def test_bad_specs_are_one_line_errors(spec, message):
    model = detector()
    with pytest.raises(ConfigError) as caught:
        freeze_parameters(model, freeze_prefixes(model, spec))
    text = str(caught.value)
    assert text.startswith(message) and "\n" not in text


def test_an_unknown_prefix_lists_the_valid_ones():
    with pytest.raises(ConfigError) as caught:
        freeze_prefixes(detector(), ["backbone.stem", "backbone.stages.p9"])
    text = str(caught.value)
    assert "valid prefixes: backbone, backbone.stem, backbone.stages.p2," in text
    assert "neck, neck.lateral.p5," in text and "head, head.m.0" in text


# ------------------------------------------------------------------------------ the module


def test_frozen_parameters_are_left_out_of_the_optimiser(make_tiny_module):
    module = make_tiny_module(freeze="backbone")
    assert module.frozen == names_under(module.model, "backbone")
    params = [p for g in module.configure_optimizers().param_groups for p in g["params"]]
    frozen = {id(p) for p in module.model.backbone.parameters()}
    assert params and not any(id(p) in frozen for p in params)
    assert len(params) == len(names_under(module.model, "neck", "head"))
    assert module.hparams.freeze == "backbone" and module.ema.frozen == set(module.frozen)


def test_the_default_module_freezes_nothing(make_tiny_module):
    module = make_tiny_module()
    assert module.hparams.freeze is None and module.frozen == [] and not module.ema.frozen
    assert all(p.requires_grad for p in module.model.parameters())
    params = [p for g in module.configure_optimizers().param_groups for p in g["params"]]
    assert len(params) == len(list(module.model.parameters()))


def test_the_module_rejects_a_bad_prefix(make_tiny_module):
    with pytest.raises(ConfigError, match="'backbone.stage' names no module with parameters"):
        make_tiny_module(freeze="backbone.stage")


def test_a_frozen_fit_keeps_the_backbone_and_trains_the_rest(tmp_path, make_tiny_module):
    from yoloz.data.datamodule import YoloDataModule

    torch.manual_seed(0)
    module = make_tiny_module(
        freeze="backbone", batch_size=4, nominal_batch_size=4, warmup_min_iters=2, autoanchor=False
    )
    before = {k: v.clone() for k, v in module.model.state_dict().items()}
    data = YoloDataModule(
        "synthetic",
        img_size=64,
        stride=32,
        batch_size=4,
        num_workers=0,
        synthetic={"num_images": 20, "width": 320, "height": 192},
        progress=False,
    )
    trainer = L.Trainer(
        accelerator="cpu",
        max_epochs=1,
        limit_train_batches=3,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=str(tmp_path),
    )
    trainer.fit(module, datamodule=data)
    assert trainer.global_step == 3
    ema = module.ema.module
    for name, param in module.model.named_parameters():
        if name.startswith("backbone."):
            assert torch.equal(param, before[name]), name  # the trained weights
            assert torch.equal(ema.get_parameter(name), before[name]), name  # and the EMA's
            assert not param.requires_grad
    head = names_under(module.model, "head")
    assert any(not torch.equal(module.model.get_parameter(n), before[n]) for n in head)
    assert any(not torch.equal(ema.get_parameter(n), before[n]) for n in head)
    # BatchNorm stays in train mode in frozen layers (YOLOv5): its statistics still move
    stats = "backbone.stem.bn.running_mean"
    assert not torch.equal(module.model.state_dict()[stats], before[stats])

    trainer.save_checkpoint(tmp_path / "frozen.ckpt")
    loaded = YoloZModule.load_from_checkpoint(tmp_path / "frozen.ckpt")
    assert loaded.frozen == module.frozen
    assert not any(p.requires_grad for p in loaded.model.backbone.parameters())


# ------------------------------------------------------------------------- the fingerprint


def train_config(*overrides: str) -> dict:
    return to_plain(compose("train", ["experiment=none", "paths.output_dir=/tmp/x", *overrides]))


def test_the_default_fingerprint_is_that_of_a_config_without_the_key():
    config = train_config()
    assert config["module"]["freeze"] is None
    without = {**config, "module": {k: v for k, v in config["module"].items() if k != "freeze"}}
    assert training_fingerprint(config) == training_fingerprint(without)
    assert training_fingerprint(train_config("module.freeze=0")) == training_fingerprint(config)


@pytest.mark.parametrize(
    ("override", "value"),
    [
        ("module.freeze=backbone", "backbone"),
        ("module.freeze=backbone+neck", "backbone+neck"),
        ("module.freeze=[backbone.stem,backbone.stages.p2]", CSP_UNITS[:2]),
        ("module.freeze=3", 3),
    ],
)
def test_a_freeze_override_composes_and_changes_the_fingerprint(override, value):
    config = train_config(override)
    assert config["module"]["freeze"] == value
    assert training_fingerprint(config) != training_fingerprint(train_config())
