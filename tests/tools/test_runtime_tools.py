import pytest
import torch


def test_gpu_check_says_when_there_is_no_gpu(load_tool, capsys):
    if torch.cuda.is_available():
        pytest.skip("a CUDA machine runs the real check")
    assert load_tool("gpu_check").main([]) == 1
    assert "no CUDA device" in capsys.readouterr().err


def test_bench_latency_times_runtimes_beside_torch(load_tool, capsys):
    pytest.importorskip("onnxruntime")
    bench = load_tool("bench_latency")
    args = bench.parse_args(
        ["yolov5_n", "--img-size", "64", "--runs", "3", "--warmup", "1", "--backend", "onnxruntime"]
    )
    args.int8 = True
    args.calib_images = 2
    rows = {row.model: row for row in bench.benchmark(args)}
    assert set(rows) == {"yolov5_n", "yolov5_n [onnxruntime]", "yolov5_n [onnxruntime int8]"}
    fp32, int8 = rows["yolov5_n [onnxruntime]"], rows["yolov5_n [onnxruntime int8]"]
    assert (
        fp32.backend == "onnxruntime"
        and fp32.torch_ratio > 0
        and fp32.params == rows["yolov5_n"].params
    )
    assert int8.backend == "onnxruntime int8" and int8.fp32_ratio > 0
    table = bench.format_table(list(rows.values()), args)
    assert "paired ratio to torch" in table and "| onnxruntime int8 |" in table


def test_paired_ratio_is_the_median_of_round_ratios(load_tool):
    bench = load_tool("bench_latency")
    times = {"a": [2.0, 4.0, 9.0], "b": [1.0, 1.0, 3.0]}
    assert bench.paired_ratio(times, "a", "b") == 3.0
    assert bench.paired_ratio(times, "a", "missing") != bench.paired_ratio(times, "a", "missing")
