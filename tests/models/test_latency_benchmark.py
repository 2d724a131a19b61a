import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

TOOL = Path(__file__).resolve().parents[2] / "tools" / "bench_latency.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_latency", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_latency"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_baselines_are_added_and_matched_by_scale(bench):
    assert bench.baseline_of("yoloz_s") == "yolov5_s"
    assert bench.with_baselines(["yoloz_s", "yolov5_n", "yoloz_n"]) == [
        "yolov5_s",
        "yoloz_s",
        "yolov5_n",
        "yoloz_n",
    ]


def test_small_run_prints_a_table_and_writes_json(bench, tmp_path, capsys):
    out = tmp_path / "latency.json"
    argv = ["yoloz_n", "--img-size", "64", "--warmup", "0", "--runs", "2", "--threads", "1"]
    assert bench.main([*argv, "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| yolov5_n | 1,872,157 |" in table
    assert "x yolov5_n |" in table
    rows = {row["model"]: row for row in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"yolov5_n", "yoloz_n"}
    assert rows["yolov5_n"]["ratio"] == 1.0
    base, variant = rows["yolov5_n"], rows["yoloz_n"]
    assert math.isclose(variant["ratio"], variant["median_ms"] / base["median_ms"])
    assert variant["p90_ms"] >= variant["median_ms"] > 0


def test_bad_image_size_is_rejected(bench):
    with pytest.raises(SystemExit):
        bench.parse_args(["yolov5_n", "--img-size", "100"])


def test_experiments_are_compared_with_the_preset_they_override(bench):
    assert bench.baseline_of("study_fpn") == "yolov5_s"
    assert bench.baseline_of("study_yoloz") == "yolov5_s"
    assert bench.baseline_of("study_deep", "m") == "yolov5_m"
    expanded = bench.expand_study(["study"])
    assert "study_xs_exclusive" in expanded and "quickstart_cpu" not in expanded
    assert bench.with_baselines(["study_bifpn"]) == ["yolov5_s", "study_bifpn"]


def test_experiment_model_is_the_overlay_s_model(bench):
    model = bench.build("study_xs_exclusive", num_classes=4)
    assert [int(s) for s in model.strides] == [4, 8, 16]


def test_reference_without_the_upstream_package_says_how_to_get_it(bench, monkeypatch):
    monkeypatch.setitem(sys.modules, "yolov5", None)  # import yolov5 now raises ImportError
    with pytest.raises(SystemExit, match="pip install yolov5"):
        bench.prepare_reference(
            "yolov5_n", 80, bench.torch.device("cpu"), bench.torch.contiguous_format
        )


def test_reference_rows_are_timed_beside_the_baseline(bench, capsys):
    pytest.importorskip("yolov5.models.yolo")
    argv = ["yolov5_n", "--reference", "--img-size", "64", "--warmup", "0", "--runs", "2"]
    assert bench.main(argv) == 0
    table = capsys.readouterr().out
    assert "| reference yolov5_n | 1,872,157 |" in table
