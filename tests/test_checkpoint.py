"""yoloz.checkpoint: safe loading and validation, the one anchors.yaml layout."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from yoloz.checkpoint import (
    check_checkpoint_container,
    load_checkpoint_file,
    read_anchors_yaml,
    safe_load,
    validate_checkpoint,
    write_anchors_yaml,
)
from yoloz.errors import CheckpointError, ConfigError

YOLOV5_ANCHORS = np.array(
    [
        [[10, 13], [16, 30], [33, 23]],
        [[30, 61], [62, 45], [59, 119]],
        [[116, 90], [156, 198], [373, 326]],
    ],
    dtype=np.float64,
)


# ------------------------------------------------------------------------ loading checkpoints


def test_container_check(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        check_checkpoint_container(tmp_path / "none.ckpt")
    with pytest.raises(CheckpointError, match="is a folder"):
        check_checkpoint_container(tmp_path)
    empty = tmp_path / "empty.ckpt"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match="not a PyTorch zip archive"):
        check_checkpoint_container(empty)
    truncated = tmp_path / "truncated.ckpt"
    torch.save({"x": torch.zeros(100)}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="not a PyTorch zip archive"):
        check_checkpoint_container(truncated)
    good = tmp_path / "good.pt"
    torch.save({"x": torch.zeros(3)}, good)
    assert check_checkpoint_container(str(good)) == good


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


def test_safe_load_refuses_pickled_objects(tmp_path):
    marker = tmp_path / "marker.txt"
    path = tmp_path / "evil.pt"
    torch.save({"weights": torch.zeros(2), "payload": _Payload(marker)}, path)
    with pytest.raises(CheckpointError, match="refused to load"):
        safe_load(path)
    assert not marker.exists()
    weights = tmp_path / "weights.pt"
    torch.save({"weights": torch.ones(2)}, weights)
    assert torch.equal(safe_load(weights)["weights"], torch.ones(2))


def test_bad_checkpoints_give_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint_file(tmp_path / "missing.ckpt")
    with pytest.raises(CheckpointError, match="is a folder"):
        load_checkpoint_file(tmp_path)
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint_file(junk)
    weights = tmp_path / "weights.pt"
    torch.save({"conv.weight": torch.zeros(2)}, weights)
    with pytest.raises(CheckpointError, match="not a Lightning checkpoint"):
        load_checkpoint_file(weights)
    other = tmp_path / "other.ckpt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="not a yoloz"):
        load_checkpoint_file(other)
    pickled = tmp_path / "pickled.ckpt"
    pickled.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(CheckpointError):
        load_checkpoint_file(pickled)


def test_valid_checkpoint_passes(tmp_path):
    ckpt = {"state_dict": {}, "hyper_parameters": {"model": {"name": "x"}, "num_classes": 2}}
    assert validate_checkpoint(ckpt, "m.ckpt") is ckpt
    path = tmp_path / "m.ckpt"
    torch.save(ckpt, path)
    assert load_checkpoint_file(path)["hyper_parameters"]["num_classes"] == 2


# ------------------------------------------------------------------------------ anchors.yaml


def test_anchors_yaml_layout_and_round_trip(tmp_path):
    report = {"mode": "check", "bpr_before": np.float64(0.9), "anchors": "never written"}
    path = write_anchors_yaml(
        tmp_path / "run" / "anchors.yaml",
        torch.as_tensor(YOLOV5_ANCHORS / 3, dtype=torch.float64),
        levels=[3, 4, 5],
        strides=[8, 16, 32],
        report=report,
    )
    content = yaml.safe_load(path.read_text())
    assert list(content) == ["anchors", "levels", "strides", "mode", "bpr_before"]
    assert content["levels"] == ["P3", "P4", "P5"] and content["strides"] == [8, 16, 32]
    assert content["bpr_before"] == 0.9
    np.testing.assert_array_equal(read_anchors_yaml(path), YOLOV5_ANCHORS / 3)
    # levels given as names, no strides, no report: only what is known is written
    bare = write_anchors_yaml(tmp_path / "bare.yaml", YOLOV5_ANCHORS, levels=["P3", "P4", "P5"])
    assert yaml.safe_load(bare.read_text()) == {
        "anchors": YOLOV5_ANCHORS.tolist(),
        "levels": ["P3", "P4", "P5"],
    }
    with pytest.raises(ValueError, match="levels, anchors, 2"):
        write_anchors_yaml(tmp_path / "bad.yaml", YOLOV5_ANCHORS.reshape(-1, 2))


def test_read_anchors_yaml_accepts_earlier_layouts_and_rejects_broken_files(tmp_path):
    nested = tmp_path / "nested.yaml"  # tools/autoanchor.py before the layouts were merged
    nested.write_text(yaml.safe_dump({"anchors": YOLOV5_ANCHORS.tolist(), "report": {"x": 1}}))
    np.testing.assert_array_equal(read_anchors_yaml(nested), YOLOV5_ANCHORS)
    for name, text in {
        "broken.yaml": "anchors: [1, 2]\n",
        "ragged.yaml": "anchors: [[[1, 2]], [[1, 2], [3]]]\n",
        "other.yaml": "levels: [P3]\n",
        "invalid.yaml": "anchors: [\n",
    }.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ConfigError, match=name):
            read_anchors_yaml(tmp_path / name)
    with pytest.raises(ConfigError, match="missing.yaml"):
        read_anchors_yaml(tmp_path / "missing.yaml")
