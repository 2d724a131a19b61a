import json
import sys

import pytest
import yaml

from yoloz.errors import ConfigError
from yoloz.settings import SliceOptions


@pytest.fixture(scope="module")
def bench_slicing(load_tool):
    return load_tool("bench_slicing")


def test_settings_and_passes(bench_slicing):
    assert bench_slicing.parse_setting("whole", 0.2, 320)["slice"] is None
    assert bench_slicing.parse_setting("whole@640", 0.2, 320)["img_size"] == 640
    sliced = bench_slicing.parse_setting("640", 0.25, 320)
    assert sliced["slice"] == SliceOptions(size=640, overlap=0.25) and sliced["img_size"] == 320
    assert bench_slicing.parse_setting("640:tiles", 0.2, 320)["slice"].full is False
    assert bench_slicing.parse_setting("640:keepcut", 0.2, 320)["slice"].drop_cut is False
    with pytest.raises(ConfigError, match="whole, whole@N"):
        bench_slicing.parse_setting("640:fast", 0.2, 320)
    assert bench_slicing.passes((768, 1280), SliceOptions(size=640)) == 7
    assert bench_slicing.passes((768, 1280), SliceOptions(size=640, full=False)) == 6
    assert bench_slicing.passes((768, 1280), SliceOptions(size=2000)) == 1
    assert bench_slicing.passes((768, 1280), None) == 1


def test_a_run_writes_the_rows(bench_slicing, tmp_path, monkeypatch, untrained_checkpoint):
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

    data = generate_dataset(
        tmp_path / "cones", SyntheticConfig(num_images=10, width=320, height=192, seed=4), 1, False
    )
    run = tmp_path / "run"
    untrained_checkpoint(run, img_size=64).rename(run / "best.ckpt")
    node = {"_target_": "yoloz.data.datamodule.YoloDataModule", "data": str(data)}
    (run / "config.yaml").write_text(yaml.safe_dump({"data": node}))
    out = tmp_path / "bench.json"
    argv = ["bench_slicing.py", str(run / "best.ckpt"), "--settings", "whole", "128"]
    argv += ["--latency-images", "1", "--warmup", "0", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    assert bench_slicing.main() == 0
    document = json.loads(out.read_text())
    assert [r["setting"] for r in document["rows"]] == ["whole", "128"]
    assert document["rows"][1]["passes_per_image"] == 7
    assert document["rows"][0]["slice"] is None and document["rows"][1]["slice"]["size"] == 128
    assert all(r["latency_ms"] > 0 and "map50_small" in r for r in document["rows"])
