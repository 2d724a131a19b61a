import json
from functools import partial
from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

from yoloz.tasks.api import compose_config


def test_plan_picks_lr0_then_draws_the_input_size_curve_then_the_ablation(cpu_study, monkeypatch):
    monkeypatch.setattr(cpu_study, "trains_the_baseline", lambda variant, size: False)
    jobs = cpu_study.plan()
    names = [job.name for job in jobs]
    assert len(names) == len(set(names))
    assert names[:2] == ["study_lr005-seed0", "study_yolov5-seed0"]
    curve = [f"study_{v}-seed{s}" for s in (0, 1, 2) for v in ("yolov5", "yoloz")]
    curve += [f"study_{v}-416-seed{s}" for s in (0, 1, 2) for v in ("yolov5", "yoloz")]
    curve += [f"study_{v}-640-seed{s}" for s in (0, 1, 2) for v in ("yolov5", "yoloz")]
    assert [n for n in names[2:] if n in curve or n == "study_yolov5-seed0"] == curve[1:]
    assert names[-6:] == [f"study_{v}_s-seed{s}" for s in (0, 1, 2) for v in ("yolov5", "yoloz")]
    ablation = set(cpu_study.VARIANTS) - {"yolov5", "yoloz", "deep", "wide"}
    for variant in ablation:
        assert {j.seed for j in jobs if j.variant == variant} == {0, 1, 2}, variant
    assert {j.variant for j in jobs} == set(cpu_study.VARIANTS) - {"deep", "wide"}


def test_variants_left_out_of_the_plan_compose_the_training_of_a_pair_job(cpu_study, tmp_path):
    from yoloz.provenance import training_fingerprint

    def fingerprint(job):
        cfg = compose_config(job.overrides(), tmp_path)
        return training_fingerprint(OmegaConf.to_container(cfg, resolve=True))

    assert fingerprint(cpu_study.Job("deep", 0)) == fingerprint(cpu_study.Job("yolov5", 0))
    assert fingerprint(cpu_study.Job("wide", 0)) == fingerprint(cpu_study.Job("yolov5", 0, "s"))
    assert fingerprint(cpu_study.Job("wide", 0)) != fingerprint(cpu_study.Job("yolov5", 0))
    assert set(cpu_study.duplicates(cpu_study.plan())) == set()
    assert cpu_study.duplicates([cpu_study.Job("deep", 0)]) == {"deep": "yolov5"}


def test_every_job_composes_with_the_same_protocol(cpu_study, tmp_path):
    protocol = None
    for job in cpu_study.plan():
        cfg = compose_config(job.overrides(), tmp_path)
        assert cfg.model.name.endswith(f"_{job.scale}") and cfg.img_size == job.img_size
        assert cfg.seed == job.seed
        assert cfg.trainer.max_epochs == 20 and cfg.hyp.optimizer == "AdamW"
        assert cfg.data.synthetic.num_images == 800
        expected_lr = {"lr02": 0.008, "lr005": 0.002}.get(job.variant, 0.004)
        assert cfg.hyp.lr0 == expected_lr, job.name
        same = (cfg.batch_size, cfg.nominal_batch_size, cfg.hyp.warmup_epochs, cfg.latency)
        assert cfg.data.cache_images == "ram"
        protocol = protocol or same
        assert same == protocol


def test_the_baseline_job_trains_the_parity_checked_baseline(cpu_study, tmp_path):
    import sys

    from yoloz.provenance import training_fingerprint

    parity = sys.modules["parity_yolov5"].PROTOCOLS["study"]

    def fingerprint(overrides):
        cfg = compose_config(overrides, tmp_path)
        return training_fingerprint(OmegaConf.to_container(cfg, resolve=True))

    # the baseline at the parity recipe's lr0 (0.002, the lr x0.5 variant since lr0 is 0.004)
    ours = fingerprint(cpu_study.Job("lr005", 0).overrides())
    assert ours == fingerprint([*parity.yoloz_overrides(), "seed=0"])
    assert ours != fingerprint([*cpu_study.Job("lr005", 0).overrides(), "hyp.warmup_epochs=2"])
    baseline = fingerprint(cpu_study.Job("yolov5", 0).overrides())
    assert baseline == fingerprint([*parity.yoloz_overrides(), "seed=0", "hyp.lr0=0.004"])


def test_latency_round_robin_writes_one_file_per_finished_run(cpu_study, tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    shapes = {"a": [64, 96], "b": [64, 96], "c": [96, 128]}
    for name, model in (("a", "yolov5_n"), ("b", "yoloz_n"), ("c", "yolov5_n")):
        folder = runs / name
        folder.mkdir(parents=True)
        cfg = compose_config([f"model={model}", "experiment=none"], tmp_path)
        model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
        (folder / "config.yaml").write_text(yaml.safe_dump({"model": model_cfg}))
        results = {"class_names": ["a", "b"], "latency": {"img_size": shapes[name]}}
        (folder / "results.json").write_text(json.dumps(results))
    monkeypatch.setattr(cpu_study, "REPORT_RUNS", runs)
    rows = cpu_study.time_finished_runs(rounds=3, warmup=1, threads=1)
    assert set(rows) == {"a", "b", "c"}
    for name in rows:
        saved = json.loads((runs / name / "latency.json").read_text())
        assert saved["inference_ms"] > 0 and saved["rounds"] == 3
        assert saved["img_size"] == shapes[name] and saved["cpu_model"]
        assert saved["models_in_round"] == (1 if name == "c" else 2)  # one round per shape
        assert saved["threads"] == 1 and isinstance(saved["under_load"], bool)
        assert "host_other_share" in saved and "load_average_1m" in saved


def test_every_job_name_parses_back_to_its_job(cpu_study):
    for job in cpu_study.plan():
        assert cpu_study.parse_job(job.name) == job
    assert cpu_study.parse_job("study_yolov5-seed4") == cpu_study.Job("yolov5", 4)
    with pytest.raises(SystemExit, match="not a study job name"):
        cpu_study.parse_job("study_nosuch-seed0")


def test_adopt_refuses_a_run_that_trained_something_else(cpu_study, tmp_path):
    source = tmp_path / "run"
    source.mkdir()
    (source / "best.ckpt").write_bytes(b"")
    with pytest.raises(SystemExit, match="needs best.ckpt and config.yaml"):
        cpu_study.adopt_run(cpu_study.Job("yolov5", 1), source, tmp_path / "work", tmp_path)
    other = compose_config(cpu_study.Job("yolov5", 1).overrides() + ["hyp.lr0=0.003"], tmp_path)
    config = OmegaConf.to_container(other, resolve=True)
    (source / "config.yaml").write_text(yaml.safe_dump(config))
    with pytest.raises(SystemExit, match="trained something else than study_yolov5-seed1"):
        cpu_study.adopt_run(cpu_study.Job("yolov5", 1), source, tmp_path / "work", tmp_path)
    with pytest.raises(SystemExit, match="trained something else than study_lr02-seed2"):
        cpu_study.adopt_run(cpu_study.Job("lr02", 2), source, tmp_path / "work", tmp_path)


def _write_pair(cpu_study, runs, img_size, base, yoloz):
    """results.json files of the headline pair at ``img_size``: one value per seed a side."""
    for variant, values in (("yolov5", base), ("yoloz", yoloz)):
        for seed, value in zip(cpu_study.SEEDS, values, strict=True):
            folder = runs / cpu_study.Job(variant, seed, img_size=img_size).name
            folder.mkdir(parents=True)
            (folder / "results.json").write_text(json.dumps({"metrics": {"map50_subset": value}}))


def test_the_pair_gain_is_the_difference_of_means_with_welchs_error(cpu_study, tmp_path):
    assert cpu_study.pair_gain(256, tmp_path) is None
    _write_pair(cpu_study, tmp_path, 256, [0.59, 0.60, 0.61], [0.70, 0.72, 0.74])
    gain, error = cpu_study.pair_gain(256, tmp_path)
    assert gain == pytest.approx(0.12)
    assert error == pytest.approx((0.01**2 / 3 + 0.02**2 / 3) ** 0.5)


@pytest.mark.parametrize(
    ("yoloz_at_416", "size"),
    [
        ([0.66, 0.68, 0.70], 416),  # gain 0.08 against 0.12: z = 0.04 / 0.0168 = 2.4
        ([0.67, 0.69, 0.71], 256),  # gain 0.09: z = 1.8, within two standard errors
        ([0.72, 0.74, 0.76], 256),  # a larger gain at 416 px never makes 256 px the unfair one
    ],
)
def test_the_ablation_moves_to_416_px_only_when_the_gain_shrinks_beyond_two_errors(
    cpu_study, tmp_path, yoloz_at_416, size
):
    _write_pair(cpu_study, tmp_path, 256, [0.59, 0.60, 0.61], [0.70, 0.72, 0.74])
    assert cpu_study.ablation_img_size(tmp_path) is None  # the 416 px pair has not finished
    _write_pair(cpu_study, tmp_path, 416, [0.59, 0.60, 0.61], yoloz_at_416)
    assert cpu_study.ablation_img_size(tmp_path) == size


def test_the_ablation_jobs_follow_the_rules_size(cpu_study, monkeypatch):
    monkeypatch.setattr(cpu_study, "ablation_img_size", lambda: 416)
    # after the lr0 choice (the baseline at 0.002 and 0.004, 256 px)
    ablation = [j for j in cpu_study.plan()[2:] if j.variant not in cpu_study.HEADLINE]
    assert {j.img_size for j in ablation if j.scale == "n"} == {416}
    assert "study_resnet50-416-seed2" in {j.name for j in ablation}


def _write_finished(cpu_study, runs, job, tmp_path, anchors):
    folder = runs / job.name
    folder.mkdir(parents=True)
    cfg = OmegaConf.to_container(compose_config(job.overrides(), tmp_path), resolve=True)
    (folder / "config.yaml").write_text(yaml.safe_dump(cfg))
    (folder / "anchors.yaml").write_text(yaml.safe_dump({"anchors": anchors}))
    (folder / "results.json").write_text(json.dumps({"metrics": {}}))


FITTED = [[[2.5, 3.5], [3.7, 5.2], [5.0, 7.2]], [[6.8, 9.7], [9.1, 13.1], [11.9, 17.6]]]
FITTED += [[[16.0, 22.1], [20.5, 29.6], [34.2, 44.7]]]


def test_a_variant_trains_the_baseline_when_its_seed_0_had_the_same_training(cpu_study, tmp_path):
    runs = tmp_path / "runs"
    anchors3 = cpu_study.Job("anchors3", 0)
    assert not cpu_study.trains_the_baseline("anchors3", 256, runs)  # nothing finished yet
    _write_finished(cpu_study, runs, cpu_study.Job("yolov5", 0), tmp_path, FITTED)
    _write_finished(cpu_study, runs, anchors3, tmp_path, FITTED)  # auto-anchor fired: the same
    assert cpu_study.trains_the_baseline("anchors3", 256, runs)
    assert not cpu_study.trains_the_baseline("anchors3", 416, runs)
    other = [[[w + 0.1, h] for w, h in level] for level in FITTED]
    (runs / anchors3.name / "anchors.yaml").write_text(yaml.safe_dump({"anchors": other}))
    assert not cpu_study.trains_the_baseline("anchors3", 256, runs)
    _write_finished(cpu_study, runs, cpu_study.Job("fpn", 0), tmp_path, FITTED)
    assert not cpu_study.trains_the_baseline("fpn", 256, runs)  # another model


def test_a_variant_that_trains_the_baseline_runs_at_seed_0_only(cpu_study, monkeypatch):
    monkeypatch.setattr(
        cpu_study, "trains_the_baseline", lambda variant, size: variant == "anchors3"
    )
    jobs = cpu_study.plan()
    assert {j.seed for j in jobs if j.variant == "anchors3"} == {0}
    assert {j.seed for j in jobs if j.variant == "anchors5"} == {0, 1, 2}


def test_each_start_of_a_job_pins_the_avx2_kernels_and_keeps_its_host_record(
    cpu_study, tmp_path, monkeypatch
):
    import subprocess

    calls = []

    def train(command, **kwargs):
        calls.append(kwargs["env"])
        run_dir = Path(command[-1].split("=", 1)[1])
        (run_dir / "results.json").write_text("{}")
        return 0

    monkeypatch.setattr(subprocess, "call", train)
    job = cpu_study.Job("yolov5", 1, img_size=640)
    monkeypatch.setattr(
        cpu_study, "keep_small_files", partial(cpu_study.keep_small_files, runs=tmp_path / "report")
    )
    assert cpu_study.run_job(job, tmp_path / "work") == 0
    assert calls[0]["ATEN_CPU_CAPABILITY"] == "avx2" and calls[0]["ONEDNN_MAX_CPU_ISA"] == "AVX2"
    kept = json.loads((tmp_path / "report" / job.name / "host.json").read_text())
    assert len(kept) == 1 and kept[0]["job_kernels"] == {
        "ATEN_CPU_CAPABILITY": "avx2",
        "ONEDNN_MAX_CPU_ISA": "AVX2",
    }
