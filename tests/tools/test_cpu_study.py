import json

import yaml
from omegaconf import OmegaConf

from yoloz.tasks.api import compose_config


def test_plan_runs_the_headline_seeds_then_every_variant_once(cpu_study):
    jobs = cpu_study.plan()
    names = [job.name for job in jobs]
    assert len(names) == len(set(names)) == 6 + 12 + 6
    assert names[:6] == [f"study_{v}-seed{s}" for s in (0, 1, 2) for v in ("yolov5", "yoloz")]
    assert names[-6:] == [f"study_{v}_s-seed{s}" for s in (0, 1, 2) for v in ("yolov5", "yoloz")]
    assert {job.variant for job in jobs} == set(cpu_study.VARIANTS)
    assert len(cpu_study.VARIANTS) == 14


def test_every_job_composes_with_the_same_protocol(cpu_study, tmp_path):
    protocol = None
    for job in cpu_study.plan():
        cfg = compose_config(job.overrides(), tmp_path)
        assert cfg.model.name.endswith(f"_{job.scale}") and cfg.img_size == 256
        assert cfg.seed == job.seed
        assert cfg.trainer.max_epochs == 20 and cfg.hyp.optimizer == "AdamW"
        assert cfg.data.synthetic.num_images == 800
        expected_lr = {"lr02": 0.004, "lr005": 0.001}.get(job.variant, 0.002)
        assert cfg.hyp.lr0 == expected_lr, job.name
        same = (cfg.batch_size, cfg.nominal_batch_size, cfg.hyp.warmup_epochs, cfg.latency_images)
        protocol = protocol or same
        assert same == protocol


def test_latency_round_robin_writes_one_file_per_finished_run(cpu_study, tmp_path, monkeypatch):
    runs = tmp_path / "runs"
    for name, model in (("a", "yolov5_n"), ("b", "yoloz_n")):
        folder = runs / name
        folder.mkdir(parents=True)
        cfg = compose_config([f"model={model}", "experiment=none"], tmp_path)
        model_cfg = OmegaConf.to_container(cfg.model, resolve=True)
        (folder / "config.yaml").write_text(yaml.safe_dump({"model": model_cfg}))
        results = {"class_names": ["a", "b"], "latency": {"img_size": [64, 96]}}
        (folder / "results.json").write_text(json.dumps(results))
    monkeypatch.setattr(cpu_study, "REPORT_RUNS", runs)
    rows = cpu_study.time_finished_runs(rounds=3, warmup=1, threads=1)
    assert set(rows) == {"a", "b"}
    for name in rows:
        saved = json.loads((runs / name / "latency.json").read_text())
        assert saved["inference_ms"] > 0 and saved["rounds"] == 3 and saved["img_size"] == [64, 96]
        assert saved["models_in_round"] == 2
