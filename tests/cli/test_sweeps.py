"""Sweeps on real launchers: Optuna, joblib, submitit's local executor, failed jobs.

The plugins are the ``sweeps`` extra (``pip install -e ".[sweeps]"``); tests of a plugin that is
not installed are skipped. Each sweep is two tiny jobs in a ``yoloz-train`` subprocess.
"""

import importlib.util
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_module

from yoloz.config import register_resolvers
from yoloz.errors import ConfigError
from yoloz.tasks.api import optimized_metric, train_from_overrides

#: This file's additions to ``tiny_overrides``: two tiny jobs take well under a minute on two
#: CPU cores.
EXTRA = [
    "experiment=none",
    "data.synthetic.num_images=40",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "latency.num_images=2",
    "latency.warmup=1",
]

KNOBS = ("hyp.lr0", "hyp.momentum", "hyp.weight_decay", "hyp.mosaic")


@pytest.fixture
def tiny(tiny_overrides) -> list[str]:
    """The tiny job of this file: ``tiny_overrides`` and `EXTRA`."""
    return [*tiny_overrides, *EXTRA]


def plugin(name: str):
    installed = importlib.util.find_spec(f"hydra_plugins.{name}") is not None
    return pytest.mark.skipif(not installed, reason=f"{name} missing: pip install -e '.[sweeps]'")


def sweep(tmp_path: Path, tiny: Sequence[str], *args: str, timeout: int = 240) -> tuple[Path, str]:
    """Runs ``yoloz-train --multirun``; returns the sweep folder and its output (out + err).

    A key of ``args`` replaces its ``tiny`` override.
    """
    given = {a.partition("=")[0] for a in args}
    base = [a for a in tiny if a.partition("=")[0] not in given]
    sweep_dir = tmp_path / "sweep"
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    env.pop("YOLOZ_TRACEBACK", None)
    proc = subprocess.run(
        [sys.executable, "-m", "yoloz.cli.train", "-m", *base, *args],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return sweep_dir, proc.stdout + proc.stderr


def best_score(job_dir: Path) -> float:
    ckpt = torch.load(job_dir / "best.ckpt", weights_only=True, map_location="cpu")
    (state,) = [s for s in ckpt["callbacks"].values() if s.get("monitor") == "val/map50"]
    return float(state["best_model_score"])


def compose_hydra(overrides: list[str]):
    register_resolvers()
    with initialize_config_module("yoloz.conf", version_base="1.3"):
        return compose(config_name="train", overrides=overrides, return_hydra_config=True)


# ------------------------------------------------------------------------------ the metric


def test_the_task_returns_the_val_map_of_best_ckpt_or_a_test_metric(tmp_path, tiny):
    result = train_from_overrides(tiny, output_dir=tmp_path)
    value = optimized_metric("val/map50", result)
    assert value == pytest.approx(best_score(tmp_path))
    assert optimized_metric("test/map50", result) == result["results"]["metrics"]["map50"]
    assert optimized_metric(None, result) is None
    with pytest.raises(ConfigError, match="best.ckpt is chosen by val/map50"):
        optimized_metric("val/recall", result)
    with pytest.raises(ConfigError, match="no such test metric.*test/map50"):
        optimized_metric("test/map5O", result)
    assert optimized_metric("val/map50", {**result, "best_ckpt": None}) is None


def test_optimized_metric_is_a_top_level_key():
    assert compose_hydra([]).optimized_metric == "val/map50"


# ------------------------------------------------------------------------------ Optuna


@plugin("hydra_optuna_sweeper")
def test_optuna_lr_composes_with_the_four_knobs():
    cfg = compose_hydra(["hparams_search=optuna_lr"])
    assert cfg.hydra.sweeper._target_.endswith("OptunaSweeper")
    assert cfg.hydra.sweeper.direction == "maximize"
    assert set(cfg.hydra.sweeper.params) == set(KNOBS)


@plugin("hydra_optuna_sweeper")
def test_an_optuna_search_optimises_the_returned_metric_past_a_failed_trial(tmp_path, tiny):
    sweep_dir, _ = sweep(
        tmp_path,
        tiny,
        "hparams_search=optuna_lr",
        "img_size=choice(65,64)",  # 65 fails (not a multiple of 32); the sampler's seed is 0
        "hydra.sweeper.n_trials=3",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    )
    failed = json.loads((sweep_dir / "failed.json").read_text())
    assert failed and all("img_size=65" in entry["overrides"] for entry in failed)
    jobs = sorted(p.name for p in sweep_dir.iterdir() if p.is_dir() and p.name.isdigit())
    done = [j for j in jobs if (sweep_dir / j / "results.json").is_file()]
    assert jobs == ["0", "1", "2"] and sorted(done + [str(e["job"]) for e in failed]) == jobs
    found = yaml.safe_load((sweep_dir / "optimization_results.yaml").read_text())
    assert found["best_params"]["img_size"] == 64
    assert set(found["best_params"]) == {*KNOBS, "img_size"}
    assert found["best_value"] == pytest.approx(max(best_score(sweep_dir / j) for j in done))
    trial = yaml.safe_load((sweep_dir / done[0] / "config.yaml").read_text())
    assert 0.001 <= trial["hyp"]["lr0"] <= 0.05 and 0.0 <= trial["hyp"]["mosaic"] <= 1.0


# ------------------------------------------------------------------------------ failed jobs


@plugin("hydra_joblib_launcher")
def test_a_failing_job_is_recorded_and_the_parallel_sweep_goes_on(tmp_path, tiny):
    """The joblib launcher, loader workers inside its jobs, and a job that fails beside them."""
    sweep_dir, err = sweep(
        tmp_path,
        tiny,
        "hydra/launcher=parallel",
        "workers=2",
        "img_size=65,64",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    )
    (entry,) = json.loads((sweep_dir / "failed.json").read_text())
    assert entry["job"] == 0 and "img_size=65" in entry["overrides"]
    assert entry["error"].startswith("error: ") and "multiple of the stride 32" in entry["error"]
    assert entry["status"] == 2 and "\n" not in entry["error"]
    assert json.loads((sweep_dir / "0" / "failed.json").read_text()) == [entry]
    assert (sweep_dir / "1" / "results.json").is_file()  # the other job ran
    assert yaml.safe_load((sweep_dir / "1" / "config.yaml").read_text())["workers"] == 2
    assert entry["error"] in err and "Traceback" not in err
    # the parallel jobs' lines carry their number; Lightning's lines print once per job
    assert f"[#1] Results saved to {sweep_dir / '1'}" in err
    assert f"[#0] {entry['error']}" in err
    assert err.count("`Trainer.fit` stopped") == 1  # job 0 failed before its fit


def test_a_single_run_still_ends_with_one_line_and_status_2(run_command, monkeypatch, tiny):
    monkeypatch.delenv("YOLOZ_TRACEBACK", raising=False)
    status, _, err = run_command("yoloz-train", *tiny, "img_size=65")
    assert status == 2
    assert err.strip().splitlines()[-1].startswith("error: ")
    assert not list(Path.cwd().rglob("failed.json"))


# ------------------------------------------------------------------------------ launchers


@pytest.mark.slow
@plugin("hydra_submitit_launcher")
def test_submitit_local_executor_runs_two_jobs(tmp_path, tiny):
    sweep_dir, _ = sweep(
        tmp_path,
        tiny,
        "hydra/launcher=slurm_local",
        "seed=0,1",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    )
    for job in ("0", "1"):
        assert (sweep_dir / job / "results.json").is_file(), job
    assert (sweep_dir / ".submitit").is_dir()


@plugin("hydra_submitit_launcher")
def test_slurm_launcher_runs_one_task_per_gpu_of_the_trainer():
    cfg = compose_hydra(["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=4"])
    launcher = cfg.hydra.launcher
    assert launcher._target_.endswith("SlurmLauncher")
    assert launcher.gpus_per_node == launcher.tasks_per_node == 4
    assert launcher.nodes == 1 and launcher.timeout_min > 0 and launcher.mem_gb > 0
    assert "partition" in launcher
