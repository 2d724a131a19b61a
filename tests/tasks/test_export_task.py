"""``yoloz-export`` writes the export and nothing else: no run folder, no Hydra files, no log."""

from __future__ import annotations

import io
import logging
from pathlib import Path

import pytest

pytest.importorskip("onnx")


def _files(root: Path) -> list[str]:
    """Every file and folder under ``root``, relative to it, hidden ones included."""
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def test_a_checkpoint_export_creates_no_folder_under_runs(
    tmp_path, untrained_checkpoint, run_command
):
    ckpt = untrained_checkpoint(tmp_path / "weights", img_size=64)
    status, out, err = run_command("yoloz-export", f"ckpt={ckpt}", "check=false")
    assert status == 0, err
    assert f"-> {tmp_path / 'weights' / 'tiny_onnx' / 'model.onnx'}" in out
    assert _files(tmp_path) == [
        "weights",
        "weights/tiny.ckpt",
        "weights/tiny_onnx",
        "weights/tiny_onnx/metadata.yaml",
        "weights/tiny_onnx/model.onnx",
    ]


def test_a_preset_export_creates_its_export_folder_only(tmp_path, run_command):
    status, _, err = run_command("yoloz-export", "model=yolov5_n", "img_size=64", "check=false")
    assert status == 0, err
    (folder,) = (tmp_path / "runs" / "export").iterdir()
    assert _files(tmp_path) == [
        "runs",
        "runs/export",
        f"runs/export/{folder.name}",
        f"runs/export/{folder.name}/metadata.yaml",
        f"runs/export/{folder.name}/model.onnx",
    ]


class _ClosingHandler(logging.StreamHandler):
    """A handler that closes its stream on ``close`` (as absl's does with a stream it was given)."""

    def close(self) -> None:
        self.stream.close()
        super().close()


def test_a_command_leaves_the_handlers_of_earlier_code_open(tmp_path, run_command):
    stream = io.StringIO()
    handler = _ClosingHandler(stream)
    logger = logging.getLogger("yoloz-test-earlier-library")
    logger.addHandler(handler)
    try:
        status, _, err = run_command("yoloz-export", "model=yolov5_n", "img_size=64", "check=false")
        assert status == 0, err
        assert not stream.closed
    finally:
        logger.removeHandler(handler)
