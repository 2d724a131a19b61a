"""The data-loading and training-step benchmarks, on tiny inputs."""

from __future__ import annotations

import json
import sys

import pytest

TINY = ["--images", "20", "--width", "320", "--height", "192", "--img-size", "128"]


def test_throughput_per_cache_and_the_data_wait_share(bench_dataloader, capsys):
    argv = [*TINY, "--batch-size", "2", "--workers", "0", "--batches", "2"]
    argv += ["--cache", "none", "ram", "disk", "--model", "yolov5_n", "--steps", "1"]
    assert bench_dataloader.main(argv) == 0
    out = capsys.readouterr().out
    for cache in ("none", "ram", "disk"):
        assert f"(cache {cache}, 0 workers, img_size 128, batch 2, 2 batches;" in out
    assert "% of the step waits for data" in out
    assert "load average" in out


def test_feed_times_the_step_behind_each_loader_in_turn(bench_dataloader, capsys):
    argv = [*TINY, "--batch-size", "2", "--workers", "0", "1", "--cache", "none", "ram"]
    argv += ["--feed", "--rounds", "2", "--steps", "1"]
    assert bench_dataloader.main(argv) == 0
    out = capsys.readouterr().out
    assert "fed step: yolov5_n at 128, batch 2" in out
    lines = [line for line in out.splitlines() if "s per step" in line]
    assert [line.split("  ")[1].strip() for line in lines] == [
        "cache none, 0 workers",
        "cache none, 1 workers",
        "cache ram, 0 workers",
        "cache ram, 1 workers",
    ]
    assert "x 1.000 of the first" in lines[0]


def test_paired_ratios_alternate_the_order(bench_dataloader):
    calls = []
    ratios, ours, theirs, cpu = bench_dataloader.paired_ratios(
        lambda p: calls.append("a"), lambda p: calls.append("b"), [0, 1], rounds=3
    )
    assert calls == ["a", "a", "b", "b", "b", "b", "a", "a", "a", "a", "b", "b"]
    assert len(ratios) == len(ours) == len(theirs) == len(cpu) == 3


def test_reference_without_the_upstream_package_says_how_to_get_it(
    bench_dataloader, bench_train_step, monkeypatch, tmp_path
):
    monkeypatch.setitem(sys.modules, "yolov5", None)
    monkeypatch.setitem(sys.modules, "yolov5.utils.dataloaders", None)
    with pytest.raises(SystemExit, match="pip install yolov5"):
        bench_dataloader.reference_dataset(tmp_path, 128, bench_dataloader.complete_hyp(None))
    with pytest.raises(SystemExit, match="pip install yolov5"):
        bench_train_step.reference_step("yolov5_n", 64, 1, bench_train_step.torch.device("cpu"))


def test_pipeline_ratio_to_yolov5_and_the_reduced_decode_check(bench_dataloader, capsys):
    pytest.importorskip("yolov5.utils.dataloaders")
    argv = [*TINY, "--reference", "--rounds", "2", "--per-round", "2", "--reduced-decode"]
    assert bench_dataloader.main([*argv, "--compare", "3"]) == 0
    out = capsys.readouterr().out
    assert "pipeline ratio yoloz / YOLOv5 (time per image): median" in out
    assert "same resized shape (same boxes) for 100 % of images" in out
    assert "identical boxes in 3/3" in out


def test_train_step_ratio_to_yolov5(bench_train_step, capsys):
    pytest.importorskip("yolov5.models.yolo")
    argv = ["--models", "yolov5_n", "--img-size", "64", "--batch", "1", "--steps", "2"]
    assert bench_train_step.main([*argv, "--warmup", "0", "--reference"]) == 0
    out = capsys.readouterr().out
    assert "ratio to YOLOv5" in out and out.splitlines()[1].startswith("yolov5_n")


def test_train_step_cost_of_determinism(bench_train_step, capsys, tmp_path):
    before = bench_train_step.torch.are_deterministic_algorithms_enabled()
    argv = ["--models", "yolov5_n", "--img-size", "64", "--batch", "2", "--steps", "2"]
    out_json = tmp_path / "rows.json"
    assert bench_train_step.main([*argv, "--deterministic-cost", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "ratio to non-det." in out and out.splitlines()[1].startswith("yolov5_n")
    (row,) = json.loads(out_json.read_text())
    assert row["reference_ratio"] > 0 and row["reference_step_s"] > 0
    assert bench_train_step.torch.are_deterministic_algorithms_enabled() == before
