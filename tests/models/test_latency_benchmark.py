import json
import sys

import pytest

from yoloz.host import cpu_model


@pytest.fixture(scope="module")
def bench(load_tool):
    return load_tool("bench_latency")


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
    assert variant["ratio"] > 0 and base["reference_ratio"] != base["reference_ratio"]  # nan
    assert variant["p90_ms"] >= variant["median_ms"] > 0
    host = json.loads(out.read_text())["host"]
    assert host["cpu_model"] == cpu_model() and host["threads"] == 1
    assert host["cpu_capability"] == bench.torch.backends.cpu.get_cpu_capability()
    assert f"{cpu_model()} ({host['cpu_count']} cores, torch " in table


def test_bad_image_size_is_rejected(bench):
    with pytest.raises(SystemExit):
        bench.parse_args(["yolov5_n", "--img-size", "100"])


def test_image_size_is_checked_against_the_models_configs(bench):
    # study_xs_exclusive detects on P2-P4, yet its backbone still runs to P5: 32, not 16.
    assert bench.input_multiple(["yolov5_n", "study_xs_exclusive"]) == 32
    with pytest.raises(SystemExit):
        bench.parse_args(["study_xs_exclusive", "--img-size", "48"])
    assert bench.parse_args(["study_xs_exclusive", "--img-size", "64"]).img_size == 64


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


def test_ultralytics_without_its_package_says_how_to_get_it(bench, monkeypatch):
    monkeypatch.setitem(sys.modules, "ultralytics", None)
    with pytest.raises(SystemExit, match="--ultralytics needs the ultralytics package"):
        bench.prepare_ultralytics(
            "yolo26n-p2.yaml", 4, bench.torch.device("cpu"), bench.torch.contiguous_format
        )


def test_an_ultralytics_row_is_a_paired_ratio_to_the_scale_s_baseline(bench, monkeypatch):
    def stand_in(config, num_classes, device, memory_format):  # any model: the timing is tested
        return bench.prepare("yoloz_n", num_classes, device, memory_format, "n")

    monkeypatch.setattr(bench, "prepare_ultralytics", stand_in)
    argv = ["yolov5_n", "--scale", "n", "--img-size", "64", "--runs", "3", "--threads", "1"]
    args = bench.parse_args([*argv, "--num-classes", "4", "--ultralytics", "cfg/yolo26n-p2.yaml"])
    times = {}
    real_round_robin = bench.time_round_robin

    def keep_times(models, image, warmup, runs):
        times.update(real_round_robin(models, image, warmup, runs))
        return times

    monkeypatch.setattr(bench, "time_round_robin", keep_times)
    rows = {row.model: row for row in bench.benchmark(args)}
    row = rows["ultralytics yolo26n-p2"]
    assert row.baseline == "yolov5_n"
    assert row.ratio == bench.paired_ratio(times, "ultralytics yolo26n-p2", "yolov5_n")
    assert row.params == 207_969  # the stand-in yoloz_n
