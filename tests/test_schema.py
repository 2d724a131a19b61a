"""The typed ``hyp`` and ``module`` schemas: one set of defaults, one-line errors for typos."""

from __future__ import annotations

import inspect
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from omegaconf import OmegaConf

from yoloz import ops
from yoloz.config import read_config, read_option
from yoloz.data.augment import BoxFilter
from yoloz.errors import ConfigError
from yoloz.loss import YoloLoss
from yoloz.module import YoloZModule
from yoloz.schema import (
    HypSchema,
    ModuleSchema,
    complete,
    complete_hyp,
    hyp_defaults,
    keys,
    module_defaults,
)
from yoloz.settings import EVAL
from yoloz.tasks.api import compose_config

ROOT = Path(__file__).resolve().parents[1]


def compose(*overrides: str):
    return compose_config(["experiment=none", *overrides], "/tmp/unused")


# --------------------------------------------------------------------- one set of defaults


def test_the_yaml_files_hold_a_value_for_every_schema_key():
    assert list(read_option("hyp", "scratch_low")) == keys("hyp")
    module = read_config("train")["module"]
    assert list(module) == keys("module")
    assert list(module["eval_cfg"]) == keys("module.eval_cfg")


def test_the_schema_reads_its_yaml_without_the_config_module():
    """`yoloz.config` builds on the schema; the schema imports nothing of it, not even lazily."""
    import ast

    from yoloz import config, schema

    tree = ast.parse(Path(schema.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert "yoloz.config" not in imported and "yoloz" not in imported
    assert config.read_config is schema.read_config


def test_the_dataclasses_repeat_no_value():
    for schema in (HypSchema, ModuleSchema):
        with pytest.raises(TypeError):
            schema()  # every field has no default: the values live in the YAML


def test_the_composed_nodes_are_the_defaults():
    cfg = compose()
    assert OmegaConf.to_container(cfg.hyp) == hyp_defaults() == read_option("hyp", "scratch_low")
    assert OmegaConf.to_container(cfg.module) == module_defaults()
    assert OmegaConf.get_type(cfg.hyp) is HypSchema and OmegaConf.is_struct(cfg.hyp)


def test_scratch_v5_keeps_composing_and_inherits_the_keys_it_omits():
    cfg = compose("hyp=scratch_v5")
    assert cfg.hyp.lr_schedule == "cosine" and cfg.hyp.balance is None and cfg.hyp.nesterov
    assert cfg.module.clip_grad_norm is None and cfg.module.warmup_min_iters == 1000


def test_module_signature_defaults_are_the_module_node():
    params = inspect.signature(YoloZModule).parameters
    defaults = module_defaults()
    eval_cfg = defaults.pop("eval_cfg")
    assert {k: params[k].default for k in defaults} == defaults
    assert params["eval_cfg"].default is None  # None: every eval_cfg default
    assert eval_cfg == EVAL.thresholds()


def test_python_defaults_come_from_the_hyp_file():
    hyp = hyp_defaults()
    loss = YoloLoss(2, torch.ones(3, 3, 2), [8, 16, 32])
    assert (loss.box_gain, loss.obj_gain, loss.cls_gain) == (hyp["box"], hyp["obj"], hyp["cls"])
    assert (loss.anchor_t, loss.label_smoothing) == (hyp["anchor_t"], hyp["label_smoothing"])
    assert BoxFilter() == BoxFilter.from_hyp() == BoxFilter(2.0, 0.1, 100.0)


def test_no_package_code_reads_hyp_with_a_fallback():
    pattern = re.compile(r"hyp\.get\(|\.get\(\"(lr_schedule|optimizer|warmup_epochs)\"")
    offenders = [
        f"{path.relative_to(ROOT)}:{number}"
        for path in sorted((ROOT / "yoloz").rglob("*.py"))
        for number, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line)
    ]
    assert offenders == []


# ------------------------------------------------------------------------ Python mappings


def test_complete_hyp_fills_a_partial_mapping():
    hyp = complete_hyp({"lr0": 0.02, "mosaic": 0.5})
    assert list(hyp) == keys("hyp")
    assert hyp == {**hyp_defaults(), "lr0": 0.02, "mosaic": 0.5}
    assert complete_hyp(OmegaConf.create({"lrf": 0.2}))["lrf"] == 0.2
    assert complete_hyp(None) == hyp_defaults()
    assert complete_hyp(hyp) == hyp


def test_complete_fills_nested_nodes():
    module = complete("module", {"eval_cfg": {"max_det": 10}, "ema_decay": 0.0})
    assert module["eval_cfg"] == {**module_defaults()["eval_cfg"], "max_det": 10}
    assert module["ema_decay"] == 0.0 and module["clip_grad_norm"] == 10.0


@pytest.mark.parametrize(
    ("path", "mapping", "message"),
    [
        ("hyp", {"mosiac": 0}, "unknown key hyp.mosiac; did you mean hyp.mosaic?"),
        (
            "hyp",
            {"lr": 0.1},
            "unknown key hyp.lr; did you mean hyp.lrf, hyp.lr0 or hyp.lr_schedule?",
        ),
        ("module", {"clip_grad": 5}, "did you mean module.clip_grad_norm?"),
        ("module", {"eval_cfg": {"iou": 0.5}}, "did you mean module.eval_cfg.iou_thres?"),
        ("hyp", {"xyzzy": 1}, "unknown key hyp.xyzzy; hyp has: anchor_t, balance, box,"),
    ],
)
def test_unknown_keys_name_the_close_matches(path, mapping, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        complete(path, mapping)


def test_module_rejects_an_unknown_hyp_key():
    with pytest.raises(ConfigError, match=re.escape("did you mean hyp.warmup_epochs?")):
        YoloZModule({"name": "yolov5_n"}, 1, ["a"], hyp={"warmup_epoch": 1.0})


# --------------------------------------------------------------------- overrides and files

#: Override -> the one-line error (after ``error: `` on the command line).
BAD_OVERRIDES = {
    "hyp.lr=0.02": "unknown key hyp.lr; did you mean hyp.lrf, hyp.lr0 or hyp.lr_schedule?",
    "+hyp.mosiac=0": "unknown key hyp.mosiac; did you mean hyp.mosaic?",
    "module.clip_grad=5": "unknown key module.clip_grad; did you mean module.clip_grad_norm?",
}


@pytest.mark.parametrize(
    ("override", "message"),
    [
        *BAD_OVERRIDES.items(),
        ("++hyp.mosiac=0", "unknown key hyp.mosiac; did you mean hyp.mosaic?"),
        ("module.eval_cfg.iou=0.5", "did you mean module.eval_cfg.iou_thres?"),
        ("hyp.lr0=abc", "hyp.lr0=abc: Value 'abc' of type 'str' could not be converted to Float"),
        ("hyp.close_mosaic=1.5", "hyp.close_mosaic=1.5: Value '1.5' of type 'float' could not"),
        ("~hyp.mosaic", "~hyp.mosaic: hyp.mosaic cannot be deleted (its schema fixes the keys"),
    ],
)
def test_compose_config_rejects_bad_overrides(override, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        compose(override)


def test_good_overrides_still_compose():
    cfg = compose(
        "hyp=scratch_v5",
        "++hyp.optimizer=AdamW",
        "hyp.balance=[4,1,0.4]",
        "module.autoanchor=force",
        "module.clip_grad_norm=null",
        "module.eval_cfg.max_det=100",
    )
    assert cfg.hyp.optimizer == "AdamW" and cfg.hyp.balance == [4.0, 1.0, 0.4]
    assert cfg.module.autoanchor == "force" and cfg.module.clip_grad_norm is None
    assert cfg.module.eval_cfg.max_det == 100


def test_a_config_file_with_an_unknown_key_is_one_line(tmp_path):
    """Hydra's own message for a file-level typo, as `yoloz.config.compose` translates it."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import ConfigCompositionException

    from yoloz.config import _schema_error, register_resolvers

    (tmp_path / "hyp").mkdir()
    (tmp_path / "hyp" / "typo.yaml").write_text("mosiac: 0\n")
    (tmp_path / "main.yaml").write_text("defaults:\n  - schema/hyp\n  - _self_\n  - hyp: typo\n")
    register_resolvers()
    with (
        initialize_config_dir(str(tmp_path), version_base="1.3"),
        pytest.raises(ConfigCompositionException) as caught,
    ):
        hydra_compose(config_name="main")
    error = _schema_error(str(caught.value))
    assert str(error) == "hyp/typo.yaml: unknown key hyp.mosiac; did you mean hyp.mosaic?"


def train_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "yoloz.cli.train", "experiment=none", *args, "--cfg", "job"],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_console_script_prints_one_line_and_exits_2(tmp_path):
    override, message = next(iter(BAD_OVERRIDES.items()))
    proc = train_cli(override, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert proc.stderr.strip().splitlines() == [f"error: {message}"]
    assert proc.stdout == ""


@pytest.mark.parametrize(("override", "message"), BAD_OVERRIDES.items())
def test_the_command_prints_one_line_and_exits_2(override, message, run_command):
    status, out, err = run_command("yoloz-train", "experiment=none", override, "--cfg", "job")
    assert status == 2, err[-2000:]
    assert err.strip().splitlines() == [f"error: {message}"]
    assert out == ""


def test_the_command_prints_every_hyp_key(run_command):
    args = ("experiment=none", "hyp=scratch_v5", "--cfg", "job")
    status, out, err = run_command("yoloz-train", *args)
    assert status == 0, err[-2000:]
    hyp = yaml.safe_load(out)["hyp"]
    assert list(hyp) == keys("hyp") and hyp["balance"] is None and hyp["lrf"] == 0.2


def test_a_hyp_is_completed_at_the_module_and_the_data_module_only():
    package = Path(ops.__file__).parent
    completing = sorted(
        str(path.relative_to(package))
        for path in package.rglob("*.py")
        if path.name != "schema.py" and "complete_hyp(" in path.read_text()
    )
    assert completing == ["data/datamodule.py", "module.py"]
