"""Provenance of results: the training fingerprint, the code and library versions."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from yoloz.config import compose
from yoloz.plain import to_plain
from yoloz.provenance import code_version, library_versions, provenance, training_fingerprint


def fingerprint(*overrides: str) -> str:
    cfg = compose("train", ["experiment=none", "paths.output_dir=/tmp/x", *overrides])
    return training_fingerprint(to_plain(cfg))


def test_same_training_same_fingerprint():
    base = fingerprint()
    assert re.fullmatch(r"[0-9a-f]{16}", base)
    assert fingerprint() == base
    # bookkeeping, paths, the seed (recorded beside it) and speed-only settings do not count
    for override in (
        "seed=3",
        "tags=[x]",
        "paths.runs_dir=elsewhere",
        "paths.output_dir=/tmp/y",
        "workers=7",
        "trainer.enable_progress_bar=false",
        "test_after_fit=false",
        "latency.num_images=3",
        "logger=none",
    ):
        assert fingerprint(override) == base, override


@pytest.mark.parametrize(
    "override",
    [
        "hyp.lr0=0.02",
        "hyp.mosaic=0.5",
        "model=yolov5_n",
        "img_size=320",
        "batch_size=8",
        "nominal_batch_size=16",
        "trainer.max_epochs=3",
        "module.lr_lag=false",
        "module.anchor_init=fittest",
        "data.synthetic.num_images=100",
        "experiment=study_deep",
    ],
)
def test_what_changes_training_changes_the_fingerprint(override):
    assert fingerprint(override) != fingerprint()


def test_no_training_config_no_fingerprint():
    assert training_fingerprint(None) is None
    assert training_fingerprint({"ckpt": "x.ckpt"}) is None
    assert provenance(None, seed=2)["fingerprint"] is None and provenance(None, 2)["seed"] == 2


def test_code_and_library_versions():
    code = code_version()
    assert code["yoloz"]
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    if head.returncode == 0:
        assert code["commit"] == head.stdout.strip() and isinstance(code["dirty"], bool)
    else:
        assert code["commit"] is None and code["dirty"] is None
    versions = library_versions()
    assert versions["torch"] and versions["lightning"] and versions["python"]
