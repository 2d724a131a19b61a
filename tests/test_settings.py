"""yoloz.settings: the validated NMS settings and the config nodes that hold the same values."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys

import pytest

from yoloz.errors import ConfigError
from yoloz.schema import read_config
from yoloz.settings import (
    DETECT,
    EVAL,
    GRAPH,
    LATENCY,
    NMS_KEYS,
    LatencySettings,
    NMSSettings,
    SliceOptions,
    latency_settings,
    slice_options,
)


def test_the_instances_are_yolov5s_val_and_detect_settings():
    assert EVAL.thresholds() == {
        "conf_thres": 0.001,
        "iou_thres": 0.6,
        "max_det": 300,
        "multi_label": True,
    }
    assert DETECT.thresholds() == {
        "conf_thres": 0.25,
        "iou_thres": 0.45,
        "max_det": 1000,
        "multi_label": False,
    }
    assert dataclasses.replace(DETECT, max_det=300) == GRAPH
    assert NMS_KEYS == ("conf_thres", "iou_thres", "max_det", "multi_label", "agnostic", "classes")


def test_each_config_node_holds_the_values_of_its_instance():
    assert read_config("train")["module"]["eval_cfg"] == EVAL.thresholds()
    test = read_config("test")
    assert {key: test[key] for key in EVAL.thresholds()} == EVAL.thresholds()
    detect = read_config("detect")
    assert {key: detect[key] for key in ("conf_thres", "iou_thres", "max_det")} == {
        key: getattr(DETECT, key) for key in ("conf_thres", "iou_thres", "max_det")
    }
    assert (detect["agnostic_nms"], detect["classes"]) == (DETECT.agnostic, DETECT.classes)
    assert (test["confusion_conf"], test["confusion_iou"]) == (DETECT.conf_thres, DETECT.iou_thres)
    export = read_config("export")
    assert {key: export[key] for key in ("conf_thres", "iou_thres", "max_det")} == {
        key: getattr(GRAPH, key) for key in ("conf_thres", "iou_thres", "max_det")
    }


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"conf_thres": 1.5}, r"conf_thres must lie in \[0, 1\], got 1.5"),
        ({"iou_thres": -0.1}, r"iou_thres must lie in \[0, 1\], got -0.1"),
        ({"conf_thres": "high"}, r"conf_thres must be a number in \[0, 1\], got 'high'"),
        ({"conf_thres": True}, r"conf_thres must be a number"),
        ({"max_det": 0}, r"max_det must be a whole number >= 1, got 0"),
        ({"max_det": 2.5}, r"max_det must be a whole number >= 1"),
        ({"multi_label": 1}, r"multi_label must be true or false, got 1"),
        ({"agnostic": "yes"}, r"agnostic must be true or false"),
        ({"classes": [0, -1]}, r"classes must be class indices"),
        ({"classes": "[a]"}, r"classes must be class indices"),
        ({"classes": []}, r"classes must be class indices"),
    ],
)
def test_a_bad_value_is_one_error_naming_the_field(change, message):
    with pytest.raises(ConfigError, match=message):
        dataclasses.replace(DETECT, **change)


def test_values_are_normalised():
    settings = NMSSettings(conf_thres=0, iou_thres=1, max_det=5, multi_label=False, classes=2)
    assert settings.conf_thres == 0.0 and isinstance(settings.conf_thres, float)
    assert settings.classes == (2,)
    assert dataclasses.replace(settings, classes=[3, 1]).classes == (3, 1)
    assert settings.as_dict()["classes"] == [2]


def test_from_mapping_fills_from_its_base_and_names_a_close_match():
    settings = NMSSettings.from_mapping({"conf_thres": 0.3}, DETECT)
    assert settings == dataclasses.replace(DETECT, conf_thres=0.3)
    assert NMSSettings.from_mapping(None, EVAL) is EVAL
    with pytest.raises(ConfigError, match="^unknown key iou_thresh; did you mean iou_thres?"):
        NMSSettings.from_mapping({"iou_thresh": 0.5}, EVAL)
    message = "unknown key module.eval_cfg.iou; did you mean module.eval_cfg.iou_thres?"
    with pytest.raises(ConfigError, match=re.escape(message)):
        NMSSettings.from_mapping({"iou": 0.5}, EVAL, "module.eval_cfg")
    with pytest.raises(ConfigError, match="unknown key zzz; the config has: agnostic, classes"):
        NMSSettings.from_mapping({"zzz": 1}, EVAL)


def test_the_slice_nodes_hold_the_defaults_of_slice_options():
    defaults = SliceOptions().to_dict()
    for command in ("test", "detect"):
        node = dict(read_config(command)["slice"])
        assert node.pop("enabled") is False, command
        assert node == defaults, command
    assert slice_options(read_config("test")["slice"]) is None
    assert slice_options({**read_config("detect")["slice"], "enabled": True}) == SliceOptions()


def test_the_latency_nodes_of_train_and_test_are_one_protocol():
    for command in ("train", "test"):
        assert latency_settings(read_config(command)["latency"]) == LATENCY, command
        assert read_config(command)["latency"] == dataclasses.asdict(LATENCY), command
    assert latency_settings({"num_images": 5}) == dataclasses.replace(LATENCY, num_images=5)
    with pytest.raises(ConfigError, match="unknown key latency.num_image; did you mean"):
        latency_settings({"num_image": 5})
    with pytest.raises(ConfigError, match="latency.warmup must be a whole number >= 0"):
        latency_settings({"warmup": -1})
    with pytest.raises(ConfigError, match="latency.num_images must be a whole number >= 1"):
        LatencySettings(num_images=0)


def test_the_module_imports_no_pytorch():

    code = "import sys, yoloz.settings; print('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "False"
