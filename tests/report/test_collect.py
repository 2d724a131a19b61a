import json
import math
from pathlib import Path

import pytest

from yoloz.report.collect import VALUE_KEYS, ReportError, find_results, read_run


def test_find_results_sorted_and_deduplicated(multirun):
    found = find_results([multirun, multirun / "2026-01-01" / "10-00-00" / "3"])
    names = [path.parent.name for _, path in found]
    assert names == ["0", "1", "2", "3", "4", "5", "6"]  # the crashed job 7 has none
    assert all(root == multirun for root, _ in found)
    with pytest.raises(ReportError, match=r"^/no/such: no such file or folder$"):
        find_results([Path("/no/such")])


def test_read_run_takes_inference_latency_and_config_fields(tmp_path, write_run, model_cfg):
    path = write_run(
        tmp_path / "runs" / "job-seed3",
        model_cfg("n"),
        0.5,
        0.4,
        30.0,
        seed=3,
        lr0=0.002,
        epochs=12,
        img_size=320,
        small_input=0.45,
        total=41.0,
    )
    run = read_run(path, tmp_path / "runs")
    assert run.name == "job-seed3"
    assert run.lr0 == 0.002
    assert set(run.values) == set(VALUE_KEYS)
    assert run.values["latency_inference_ms"] == 30.0
    assert run.values["latency_total_in_run_ms"] == 41.0
    assert run.values["seed"] == 3 and run.values["epochs"] == 12 and run.values["img_size"] == 320
    assert run.values["map50"] == pytest.approx(0.49)  # all classes
    assert run.values["map50_subset"] == 0.5
    assert run.values["map50_small_input"] == 0.45
    assert math.isnan(run.values["map50_large"])  # -1: no large objects
    assert run.has_subset
    # A root that is the run folder or the file itself names the run by its folder.
    assert read_run(path, path.parent).name == "job-seed3"
    assert read_run(path, path).name == "job-seed3"


def test_old_files_without_new_figures(tmp_path, write_run, model_cfg):
    path = write_run(tmp_path / "a", model_cfg("s"), 0.9, 0.8, 100.0, subset=False)
    results = json.loads(path.read_text())
    results["latency"] = {"total_ms_median": 120.0}
    del results["latency_ms"]
    path.write_text(json.dumps(results))
    run = read_run(path)
    assert math.isnan(run.values["map50_small_input"])
    assert math.isnan(run.values["latency_inference_ms"])
    assert run.values["latency_total_in_run_ms"] == 120.0
    assert not run.has_subset


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        ("{not json", r"not valid JSON \(Expecting property name"),
        ("[1, 2]", "no 'metrics' section; not a yoloz results file"),
        ('{"metrics": {"map50": 0.5, "map50_small": 0.4}}', "no model config"),
        ('{"metrics": {"map50": 0.5}, "model_config": {"name": "yolov5_s"}}', "'map50_small'"),
    ],
)
def test_broken_results_name_the_file(tmp_path, content, problem):
    path = tmp_path / "bad" / "results.json"
    path.parent.mkdir()
    path.write_text(content)
    with pytest.raises(ReportError, match=f"^{path}: .*{problem}"):
        read_run(path)


def test_a_retimed_latency_beside_the_results_replaces_the_inference_figure(
    tmp_path, write_run, model_cfg
):
    path = write_run(tmp_path / "run", model_cfg("n"), 0.5, 0.4, 30.0, total=41.0)
    (path.parent / "latency.json").write_text(json.dumps({"inference_ms": 12.5, "rounds": 100}))
    run = read_run(path)
    assert run.values["latency_inference_ms"] == 12.5
    assert run.values["latency_total_in_run_ms"] == 41.0  # the run's own total stays
    assert run.latency_source == "retimed" and not run.latency_under_load
    retimed_under_load = {"inference_ms": 90.0, "under_load": True, "host_other_share": 0.4}
    (path.parent / "latency.json").write_text(json.dumps(retimed_under_load))
    assert read_run(path).latency_under_load  # a re-time under load is flagged like a run's
    (path.parent / "latency.json").write_text("{not json")
    with pytest.raises(ReportError, match="latency.json"):
        read_run(path)


def test_the_subset_is_named_by_the_file_or_else_by_the_tests_default(
    tmp_path, write_run, model_cfg
):
    path = write_run(tmp_path / "a", model_cfg("n"), 0.5, 0.4, 30.0)
    results = json.loads(path.read_text())
    results["class_names"] = ["yellow_cone", "blue_cone", "orange_cone"]
    path.write_text(json.dumps(results))
    # written before results.json named its subset: the test's default (yellow and blue)
    assert read_run(path).subset_names == ("yellow_cone", "blue_cone")
    results["class_subset"] = ["blue_cone"]
    path.write_text(json.dumps(results))
    assert read_run(path).subset_names == ("blue_cone",)
    without = write_run(tmp_path / "b", model_cfg("n"), 0.5, 0.4, 30.0, subset=False)
    assert read_run(without).subset_names == ()
