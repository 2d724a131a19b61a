"""Pure helpers of the training task (`yoloz.tasks.train`); the runs are in tests/cli."""

from __future__ import annotations

from omegaconf import OmegaConf

from yoloz.settings import LATENCY
from yoloz.tasks.train import after_fit_test_settings, describe_data, resume_command


def config(**trainer):
    return OmegaConf.create(
        {
            "trainer": {"limit_test_batches": None, "fast_dev_run": False, **trainer},
            "latency": {"num_images": 100, "warmup": 10},
        }
    )


def test_fast_dev_run_shrinks_the_test_after_fit():
    trainer_cfg, latency = after_fit_test_settings(config(fast_dev_run=True))
    assert trainer_cfg.limit_test_batches == 1 and (latency.num_images, latency.warmup) == (2, 1)
    trainer_cfg, _ = after_fit_test_settings(config(fast_dev_run=3))
    assert trainer_cfg.limit_test_batches == 3


def test_a_normal_run_tests_everything():
    trainer_cfg, latency = after_fit_test_settings(config())
    assert trainer_cfg.limit_test_batches is None and latency == LATENCY


def test_run_descriptions():
    synthetic = {"data": "synthetic", "synthetic": {"num_images": 400}}
    assert describe_data(synthetic) == "synthetic cones (400 images)"
    assert describe_data({"path": "/data/cones/data.yaml"}) == "/data/cones/data.yaml"
    assert resume_command("runs/train/x/last.ckpt") == "yoloz-train resume=runs/train/x/last.ckpt"
