import sys

import pytest
import torch
import yaml

SMALL = {"num_images": 24, "width": 320, "height": 192, "seed": 3}


@pytest.fixture(scope="module")
def study(load_tool):
    return load_tool("ultralytics_study")


@pytest.fixture()
def small_study(study, monkeypatch, tmp_path):
    """The tool on a small synthetic dataset in a cache of its own."""
    monkeypatch.setattr(study, "SYNTHETIC", SMALL)
    monkeypatch.setenv("YOLOZ_CACHE_DIR", str(tmp_path / "cache"))
    return study


def test_jobs_are_the_amended_protocol_s(study):
    names = [job.name for job in study.planned_jobs()]
    assert names == [
        "ultra_yolo26n-p2-e20-seed0",
        "ultra_yolo26n-p2-e20-seed1",
        "ultra_yolo26n-p2-e125-seed0",
        "ultra_yolo26n-p2-e125-seed1",
    ]
    assert study.job_named("ultra_yolo26n-p2-e125-seed1").epochs == 125
    with pytest.raises(SystemExit, match="no job 'ultra_x'; planned: ultra_yolo26n-p2-e20-seed0"):
        study.job_named("ultra_x")


def test_training_changes_only_size_budget_seed_and_where(study, tmp_path):
    arguments = study.UltraJob(20, 1).train_arguments(tmp_path / "d.yaml", tmp_path)
    assert arguments == {
        "data": str(tmp_path / "d.yaml"),
        "imgsz": 256,
        "epochs": 20,
        "seed": 1,
        "device": "cpu",
        "workers": 2,
        "project": str(tmp_path),
        "name": "ultra_yolo26n-p2-e20-seed1",
        "exist_ok": True,
        "pretrained": False,
    }


def test_ultralytics_gets_its_own_copy_with_an_absolute_path(small_study, tmp_path):
    dataset = small_study.study_dataset()
    before = sorted(p.relative_to(dataset) for p in dataset.rglob("*"))
    data_yaml = small_study.ultralytics_data_yaml(dataset, tmp_path / "work")
    config = yaml.safe_load(data_yaml.read_text())
    copy = tmp_path / "work" / "data" / dataset.name
    assert config["path"] == str(copy.resolve())
    assert config["names"] == {0: "yellow", 1: "blue", 2: "orange", 3: "large_orange"}
    assert (copy / config["test"]).is_dir()
    assert sorted(p.relative_to(copy) for p in copy.rglob("*")) == before
    (copy / "labels" / "train.cache").write_text("written by the trainer")
    small_study.ultralytics_data_yaml(dataset, tmp_path / "work")  # reuses the copy
    assert (copy / "labels" / "train.cache").is_file()
    assert sorted(p.relative_to(dataset) for p in dataset.rglob("*")) == before


def test_scoring_is_yoloz_s_metric_on_its_test_targets(small_study):
    dataset = small_study.study_dataset()
    targets, names = small_study.split_targets(dataset)
    test_images = sorted((dataset / "images" / "test").iterdir())
    assert sorted(targets) == sorted(p.stem for p in test_images)
    val_targets, _ = small_study.split_targets(dataset, "val")
    assert sorted(val_targets) == sorted(p.stem for p in (dataset / "images" / "val").iterdir())
    perfect = {stem: {**t, "scores": torch.ones(len(t["labels"]))} for stem, t in targets.items()}
    figures = small_study.score_predictions(perfect, targets, names)
    assert figures["map50"] == pytest.approx(1.0)
    assert figures["map50_subset"] == pytest.approx(1.0)
    assert len(figures["ap50_per_class"]) == 4
    no_yellow = {}
    for stem, pred in perfect.items():
        keep = pred["labels"] != 0
        no_yellow[stem] = {key: value[keep] for key, value in pred.items()}
    figures = small_study.score_predictions(no_yellow, targets, names)
    assert figures["ap50_per_class"][0] == 0.0
    assert figures["map50_subset"] == pytest.approx(0.5)
    first = sorted(targets)[0]
    with pytest.raises(ValueError, match=f"missing \\['{first}'\\], extra \\['x'\\]"):
        small_study.score_predictions(
            {**{s: p for s, p in perfect.items() if s != first}, "x": perfect[first]},
            targets,
            names,
        )


def test_resume_counts_finished_epochs(study, tmp_path):
    assert study.epochs_done(tmp_path) == 0
    (tmp_path / "results.csv").write_text("epoch,time\n1,2.0\n2,4.1\n")
    assert study.epochs_done(tmp_path) == 2


def test_without_ultralytics_it_says_how_to_install_it(study, monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "ultralytics", None)
    with pytest.raises(SystemExit, match="has no ultralytics; run this tool with the interpreter"):
        study.main(["run", "--work", str(tmp_path)])
    monkeypatch.setattr(study, "REPORT_RUNS", tmp_path)
    (tmp_path / "ultra_yolo26n-p2-e20-seed1").mkdir()
    (tmp_path / "ultra_yolo26n-p2-e20-seed1" / "results.json").write_text("{}")
    assert study.main(["list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[:2] == ["todo  ultra_yolo26n-p2-e20-seed0", "done  ultra_yolo26n-p2-e20-seed1"]
