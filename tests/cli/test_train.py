import csv
import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import hydra
import pytest
import torch
import yaml
from hydra import compose, initialize_config_module

from yoloz.checkpoint import load_checkpoint_file
from yoloz.config import normalise_overrides, register_resolvers
from yoloz.errors import CheckpointError, ConfigError
from yoloz.models import build_model_from_config, size_divisibility
from yoloz.tasks.api import compose_config, train_from_overrides

CONF = Path(__file__).resolve().parents[2] / "conf"

#: This file's additions to ``tiny_overrides``: a few seconds per epoch on two CPU cores.
EXTRA = [
    "data.synthetic.num_images=40",
    "trainer.log_every_n_steps=1",
    "latency.num_images=3",
    "latency.warmup=1",
]


def options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


def compose_train(overrides: list[str]):
    register_resolvers()
    with initialize_config_module("yoloz.conf", version_base="1.3"):
        cfg = compose(config_name="train", overrides=overrides, return_hydra_config=True)
    return cfg


@pytest.fixture
def tiny(tiny_overrides) -> list[str]:
    """The tiny run of this file: ``tiny_overrides`` and `EXTRA`."""
    return [*tiny_overrides, *EXTRA]


def instantiate_entries(node) -> list:
    return [hydra.utils.instantiate(v) for v in (node or {}).values() if "_target_" in v]


# ------------------------------------------------------------------------------ composition


@pytest.mark.parametrize("option", options("trainer"))
def test_every_trainer_option_instantiates(option, tmp_path):
    cfg = compose_train([f"trainer={option}", "trainer.accelerator=cpu", "trainer.precision=32"])
    trainer = hydra.utils.instantiate(cfg.trainer, default_root_dir=str(tmp_path), logger=False)
    assert trainer.max_epochs == cfg.trainer.max_epochs
    if option == "ddp":
        assert trainer.world_size == 2
        assert cfg.trainer.sync_batchnorm is True


@pytest.mark.parametrize("option", options("callbacks"))
def test_every_callbacks_option_instantiates(option, tmp_path):
    cfg = compose_train([f"callbacks={option}", f"paths.output_dir={tmp_path}"])
    callbacks = instantiate_entries(cfg.callbacks)
    assert len(callbacks) == len(cfg.callbacks or {})


@pytest.mark.parametrize("option", options("logger"))
def test_every_logger_option_instantiates(option, tmp_path):
    cfg = compose_train([f"logger={option}", f"paths.output_dir={tmp_path}"])
    loggers = instantiate_entries(cfg.logger)
    if option != "none":
        assert any(type(lg).__name__ == "CSVLogger" for lg in loggers)


@pytest.mark.parametrize("option", options("data"))
def test_every_data_option_instantiates(option, tmp_path):
    extra = [f"data.path={tmp_path / 'data.yaml'}"] if option == "yolo" else []
    cfg = compose_train([f"data={option}", *extra])
    datamodule = hydra.utils.instantiate(cfg.data, stride=size_divisibility(cfg.model))
    assert datamodule.img_size == cfg.img_size


@pytest.mark.parametrize("option", options("hyp"))
def test_every_hyp_option_composes(option):
    cfg = compose_train([f"hyp={option}"])
    assert {"lr0", "lrf", "momentum", "box", "obj", "cls"} <= set(cfg.hyp)


@pytest.mark.parametrize("option", options("experiment"))
def test_every_experiment_composes_and_builds(option):
    cfg = compose_train([f"experiment={option}"])
    model = build_model_from_config(cfg.model, 4)
    assert model.levels == list(cfg.model.levels)
    assert bool(cfg.tags) == (option != "none")


@pytest.mark.parametrize("option", options("hparams_search"))
def test_every_hparams_search_composes(option):
    if option.startswith("optuna") and not importlib.util.find_spec(
        "hydra_plugins.hydra_optuna_sweeper"
    ):
        pytest.skip("hydra-optuna-sweeper missing: pip install -e '.[sweeps]'")
    cfg = compose_train([f"hparams_search={option}"])
    assert str(cfg.hydra.mode) == "RunMode.MULTIRUN"
    assert cfg.hydra.sweeper.params


def test_study_variants_change_one_component():
    base = compose_train(["experiment=study_yolov5"]).model
    assert base.name == "yolov5_s" and (base.depth_multiple, base.width_multiple) == (0.33, 0.5)
    assert compose_train(["experiment=study_densenet"]).model.backbone.name == "densenet"
    assert compose_train(["experiment=study_bifpn"]).model.neck.name == "bifpn"
    assert list(compose_train(["experiment=study_xs_exclusive"]).model.levels) == [2, 3, 4]
    assert compose_train(["experiment=study_anchors5"]).model.anchors_per_level == 5
    anchors3 = compose_train(["experiment=study_anchors3"]).model
    assert anchors3.anchors_per_level == 3 and anchors3.anchors == "auto"
    assert compose_train(["experiment=study_lr02"]).hyp.lr0 == 0.02
    assert compose_train(["experiment=study_lr005"]).hyp.lr0 == 0.005
    assert compose_train(["experiment=study_deep"]).model.depth_multiple == 0.67
    assert base.backbone.name == "cspdarknet" and base.neck.name == "pan"


# (depth, width) of the baseline, deep and wide variants at every scale; X extrapolates.
SCALE_MULTIPLES = {
    "n": ((0.33, 0.25), (0.33, 0.25), (0.33, 0.5)),
    "s": ((0.33, 0.5), (0.67, 0.5), (0.33, 0.75)),
    "m": ((0.67, 0.75), (1.0, 0.75), (0.67, 1.0)),
    "l": ((1.0, 1.0), (1.33, 1.0), (1.0, 1.25)),
    "x": ((1.33, 1.25), (1.67, 1.25), (1.33, 1.5)),
}


@pytest.mark.parametrize("scale", list(SCALE_MULTIPLES))
def test_study_overlays_follow_the_scale(scale):
    expected = dict(zip(("yolov5", "deep", "wide"), SCALE_MULTIPLES[scale], strict=True))
    for variant, multiples in expected.items():
        model = compose_train([f"experiment=study_{variant}", f"scale={scale}"]).model
        assert model.name == f"yolov5_{scale}", variant
        assert (model.depth_multiple, model.width_multiple) == multiples, variant
    for variant in ("bifpn", "resnet50", "xs_inclusive", "anchors3", "lr005"):
        model = compose_train([f"experiment=study_{variant}", f"scale={scale}"]).model
        assert model.name == f"yolov5_{scale}", variant
        assert (model.depth_multiple, model.width_multiple) == expected["yolov5"], variant
    assert compose_train(["experiment=study_yoloz", f"scale={scale}"]).model.name == (
        f"yoloz_{scale}"
    )


def test_study_deep_at_m_prints_the_m_width_and_l_depth(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "yoloz.cli.train",
            "experiment=study_deep",
            "scale=m",
            "--cfg",
            "job",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    model = yaml.safe_load(proc.stdout)["model"]
    assert model["depth_multiple"] == 1.0 and model["width_multiple"] == 0.75
    assert model["name"] == "yolov5_m"


def test_study_sweeps_list_every_variant():
    ablation = compose_train(["hparams_search=study_ablation"])
    variants = str(ablation.hydra.sweeper.params.experiment).split(",")
    assert len(variants) == len(set(variants)) == 16
    assert set(variants) == {o for o in options("experiment") if o.startswith("study_")}
    paper = compose_train(["hparams_search=study_paper"])
    assert str(paper.hydra.sweeper.params.scale).split(",") == ["s", "m", "l", "x"]
    assert str(paper.hydra.sweeper.params.experiment) == str(
        ablation.hydra.sweeper.params.experiment
    )
    assert paper.trainer.devices == 4 and "DDPStrategy" in paper.trainer.strategy._target_
    for scale in ("s", "m", "l", "x"):  # every job of the paper's sweep
        for variant in variants:
            job = compose_train(
                ["hparams_search=study_paper", f"scale={scale}", f"experiment={variant}"]
            )
            assert job.model.name.endswith(f"_{scale}") and job.trainer.devices == 4
            assert job.img_size == 640 and job.trainer.max_epochs == 300 and job.batch_size == 16


def test_quickstart_defaults_follow_the_machine():
    cfg = compose_config([], "/tmp/unused")
    if torch.cuda.is_available():
        assert cfg.model.name == "yoloz_s" and cfg.img_size == 640
        assert "gpu" in cfg.tags
    else:
        assert cfg.model.name == "yoloz_n" and cfg.img_size == 256
        assert "cpu" in cfg.tags and cfg.hyp.optimizer == "AdamW"
    assert cfg.data.data == "synthetic" and "quickstart" in cfg.tags
    plain = compose_config(["experiment=none"], "/tmp/unused")
    assert plain.img_size == 640 and plain.nominal_batch_size == 64
    assert plain.trainer.max_epochs == 300 and plain.hyp.optimizer == "SGD"


def test_values_are_overridable():
    cfg = compose_config(
        ["model=yoloz_m", "trainer=ddp", "trainer.devices=4", "hyp.lr0=0.02"], "/tmp/unused"
    )
    assert cfg.model.name == "yoloz_m"
    assert cfg.trainer.devices == 4 and cfg.trainer.sync_batchnorm
    assert cfg.hyp.lr0 == 0.02


def test_data_path_override_becomes_the_yolo_option(tmp_path):
    data = tmp_path / "my data" / "data.yaml"
    out = normalise_overrides([f"data={data}", "hyp.lr0=0.1", "data=synthetic_cones"])
    assert out[0] == "data=yolo"
    assert out[1].startswith("data.path=") and "my data" in out[1]
    assert out[2:] == ["hyp.lr0=0.1", "data=synthetic_cones"]
    cfg = compose_config([f"data={data}"], tmp_path / "run")
    assert Path(cfg.data.path) == data.resolve()


# --------------------------------------------------------------------------------- training


def test_fast_dev_run_through_compose(tmp_path, tiny):
    result = train_from_overrides([*tiny, "trainer.fast_dev_run=true"], output_dir=tmp_path)
    assert result["global_step"] >= 1
    assert "map50" in result["results"]["metrics"]
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["model"] == "yolov5_n" and saved["config"]["img_size"] == 64
    assert saved["class_subset"] == ["yellow", "blue"]  # what the *_subset figures average
    assert (tmp_path / "config.yaml").is_file() and (tmp_path / "anchors.yaml").is_file()
    # fast_dev_run shrinks the test after fit too (2 timed latency images; tests/tasks)
    assert saved["latency"]["num_images"] == 2
    # the test after fit writes YOLOv5's test plots beside results.json
    for name in ("val_batch0_labels.jpg", "val_batch0_pred.jpg", "F1_curve.png", "R_curve.png"):
        assert (tmp_path / name).is_file(), name


def test_run_folder_contents_then_resume(tmp_path, tiny):
    first = train_from_overrides(
        [*tiny, "trainer.max_epochs=1", "trainer.limit_train_batches=3", "ckpt_every_n_steps=2"],
        output_dir=tmp_path,
    )
    for name in ("config.yaml", "anchors.yaml", "best.ckpt", "last.ckpt", "metrics.csv"):
        assert (tmp_path / name).is_file(), name
    assert first["global_step"] == 3
    config = yaml.safe_load((tmp_path / "config.yaml").read_text())
    assert config["model"]["name"] == "yolov5_n" and config["paths"]["output_dir"] == str(tmp_path)
    anchors = yaml.safe_load((tmp_path / "anchors.yaml").read_text())
    assert len(anchors["anchors"]) == 3 and "bpr_before" in anchors
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert any(r.get("val/map50") not in (None, "") for r in rows)
    assert any(r.get("val/loss") not in (None, "") for r in rows)
    results = json.loads((tmp_path / "results.json").read_text())
    assert {"map50", "map50_small", "per_class"} <= set(results["metrics"])
    assert results["latency_ms"] > 0
    # every checkpoint loads with weights_only=True and carries the EMA and the loop state
    for name in ("best.ckpt", "last.ckpt"):
        ckpt = torch.load(tmp_path / name, weights_only=True)
        assert any(k.startswith("ema.module.") for k in ckpt["state_dict"])
        assert ckpt["optimizer_states"] and "yoloz_state" in ckpt
    anchors_before = load_checkpoint_file(tmp_path / "last.ckpt")["state_dict"][
        "model.head.anchors"
    ]
    first_rows = (tmp_path / "metrics.csv").read_text().splitlines()[1:]
    epochs = [r["epoch"] for r in csv.DictReader((tmp_path / "results.csv").open())]
    assert epochs == ["0"] and (tmp_path / "results.png").is_file()
    assert (tmp_path / "labels.png").is_file()
    assert [(tmp_path / f"train_batch{i}.jpg").is_file() for i in range(4)] == [True] * 3 + [False]

    resumed = train_from_overrides(
        [f"resume={tmp_path / 'last.ckpt'}", "trainer.max_epochs=2", "test_after_fit=false"],
        output_dir=tmp_path / "ignored",
    )
    assert resumed["run_dir"] == str(tmp_path)
    assert resumed["global_step"] == 6 and resumed["epoch"] == 2
    last = load_checkpoint_file(tmp_path / "last.ckpt")
    assert torch.equal(last["state_dict"]["model.head.anchors"], anchors_before)
    assert last["yoloz_state"]["iteration"] == 6
    assert not (tmp_path / "ignored").exists()
    # the resumed run appends to metrics.csv and results.csv: the first run's rows are kept, once
    rows = list(csv.DictReader((tmp_path / "metrics.csv").open()))
    assert len(rows) > len(first_rows)
    val_epochs = [r["epoch"] for r in rows if r.get("val/map50") not in (None, "")]
    assert val_epochs == ["0", "1"]
    steps = [r["step"] for r in rows if r.get("train/loss") not in (None, "")]
    assert len(steps) == len(set(steps)) == 6
    results_rows = list(csv.DictReader((tmp_path / "results.csv").open()))
    assert [r["epoch"] for r in results_rows] == ["0", "1"]
    expected = {"train/box_loss", "val/obj_loss", "precision", "recall", "map50", "map"}
    assert expected | {"map50_small", "lr/pg0", "lr/pg2"} <= set(results_rows[0])


def test_resume_rejects_bad_checkpoints(tmp_path, tiny):
    with pytest.raises(CheckpointError, match="not found"):
        train_from_overrides([*tiny, f"resume={tmp_path / 'nope.ckpt'}"], output_dir=tmp_path)
    with pytest.raises(CheckpointError, match="no last.ckpt"):
        train_from_overrides([*tiny, "resume=last", f"paths.runs_dir={tmp_path}"], tmp_path)


def test_batch_must_split_over_processes(tmp_path):
    from yoloz.tasks.build import per_device_batch

    assert per_device_batch(16, 2) == 8
    with pytest.raises(ConfigError, match="split evenly"):
        per_device_batch(5, 2)


# ----------------------------------------------------------------------------- command line


def run_cli(args: list[str], cwd: Path, **kwargs) -> subprocess.Popen:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "yoloz.cli.train", *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kwargs,
    )


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("img_sise=320", "unknown key img_sise; did you mean img_size?"),
        ("trainer.max_epoch=3", "unknown key trainer.max_epoch; did you mean trainer.max_epochs"),
        (
            "optimized_metrik=val/map",
            "unknown key optimized_metrik; did you mean optimized_metric?",
        ),
        ("trainer.gradient_clip_val=1", "add it with +trainer.gradient_clip_val="),
    ],
)
def test_misspelled_top_level_and_trainer_keys_name_close_matches(override, message, tiny):
    with pytest.raises(ConfigError) as caught:
        compose_config([*tiny, override], output_dir="unused")
    assert message in str(caught.value) and "\n" not in str(caught.value)


def test_known_top_level_and_trainer_keys_pass_the_key_check(tiny):
    overlay_keys = ["tags=[a]", "trainer.sync_batchnorm=true", "init_from=null"]
    cfg = compose_config(
        [*tiny, "experiment=study_lr02", "trainer=ddp", "trainer.strategy.start_method=popen"]
        + overlay_keys
        + ["+trainer.gradient_clip_val=1", "+foo=1"],
        output_dir="unused",
    )
    assert cfg.trainer.gradient_clip_val == 1 and cfg.foo == 1


@pytest.mark.parametrize("override", ["img_sise=320", "trainer.max_epoch=3"])
def test_cli_reports_hydra_level_mistakes_on_one_line(override, tmp_path, run_command):
    status, _, err = run_command("yoloz-train", override, f"hydra.run.dir={tmp_path / 'run'}")
    assert status == 2, err
    lines = [line for line in err.strip().splitlines() if not line.startswith("yoloz-train: ")]
    assert (
        len(lines) == 1
        and lines[0].startswith("error: unknown key ")
        and "did you mean" in lines[0]
    )
    assert not (tmp_path / "run").exists()


def test_cli_reports_user_errors_on_one_line(tmp_path):
    args = [f"data={tmp_path / 'missing' / 'data.yaml'}", "model=yolov5_n", "img_size=64"]
    proc = run_cli([*args, f"hydra.run.dir={tmp_path / 'run'}"], tmp_path)
    _, err = proc.communicate(timeout=240)
    assert proc.returncode == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("error: ") and "data.yaml" in last
    assert "Traceback" not in err


def steps_in(path: Path) -> tuple[int, int, bool]:
    """(global step, epoch, whether the checkpoint was taken mid-epoch)."""
    ckpt = torch.load(path, weights_only=True, map_location="cpu")
    progress = ckpt["loops"]["fit_loop"]["epoch_loop.batch_progress"]
    mid_epoch = progress["current"]["completed"] > 0 and not progress["is_last_batch"]
    return int(ckpt["global_step"]), int(ckpt["epoch"]), bool(mid_epoch)


def interrupt_mid_epoch(
    victims: dict[Path, tuple[subprocess.Popen, signal.Signals, bool, range]],
) -> None:
    """Signals each victim once its ``last.ckpt`` is a mid-epoch one of a step in a range.

    ``(process, signal, group, steps)``: the victim is signalled when ``last.ckpt`` holds a
    step in ``steps`` in the middle of an epoch. A group victim (its own
    session, as a terminal's foreground job) gets the signal sent to its whole process group,
    loader workers included, as a terminal's Ctrl-C does. The victims are watched together.
    """
    waiting = dict(victims)
    seen: dict[Path, list[tuple[int, bool]]] = {last: [] for last in victims}
    stamps: dict[Path, tuple[int, int]] = {}
    deadline = time.time() + 400
    while waiting and time.time() < deadline:
        for last, (victim, sig, group, steps) in list(waiting.items()):
            if victim.poll() is not None:
                raise AssertionError(f"{last.parent.name} ended unsignalled; saw {seen[last]}")
            try:
                stat = last.stat()
            except FileNotFoundError:
                continue
            stamp = (stat.st_mtime_ns, stat.st_size)
            if stamps.get(last) == stamp:  # read only a checkpoint not read before
                continue
            try:
                step, _, mid_epoch = steps_in(last)
            except Exception:  # being written
                continue
            stamps[last] = stamp
            if not seen[last] or seen[last][-1] != (step, mid_epoch):
                seen[last].append((step, mid_epoch))
            if step in steps and mid_epoch:
                if group:
                    os.killpg(victim.pid, sig)
                else:
                    victim.send_signal(sig)
                del waiting[last]
        time.sleep(0.02)


def same_weights(a: Path, b: Path) -> bool:
    """Whether two checkpoints hold bit-identical model and EMA tensors."""
    sa, sb = (torch.load(p, weights_only=True, map_location="cpu")["state_dict"] for p in (a, b))
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_sigkill_or_sigint_mid_epoch_then_resume_is_bit_identical_to_no_interruption(
    tmp_path, tiny
):
    """Also a terminal's Ctrl-C: SIGINT to the process group, loader workers included."""
    common = [
        *(arg for arg in tiny if not arg.startswith("data.synthetic.num_images=")),
        "data.synthetic.num_images=80",  # 13 steps an epoch: room to stop mid-epoch
        "trainer.max_epochs=2",
        "ckpt_every_n_steps=2",
        "test_after_fit=false",
        "trainer.limit_val_batches=1",
    ]
    folders = {"ref": None, "killed": signal.SIGKILL, "stopped": signal.SIGINT, "ctrl_c": None}
    procs = {
        f: run_cli([*common, f"hydra.run.dir={tmp_path / f}"], tmp_path)
        for f in folders
        if f != "ctrl_c"
    }
    procs["ctrl_c"] = run_cli(
        [*common, "workers=2", f"hydra.run.dir={tmp_path / 'ctrl_c'}"],
        tmp_path,
        start_new_session=True,
    )
    victims = {
        tmp_path / f / "last.ckpt": (procs[f], sig, False, range(2, 6))
        for f, sig in folders.items()
        if sig
    }
    # in the second epoch (13 steps an epoch: steps 14-26), with its loader workers running,
    # early enough that the batch the signal lands in is not the fit's last one, and over five
    # checkpoints (14-22) so that a watcher slowed by a loaded machine still sees one
    victims[tmp_path / "ctrl_c" / "last.ckpt"] = (
        procs["ctrl_c"],
        signal.SIGINT,
        True,
        range(14, 23),
    )
    interrupt_mid_epoch(victims)
    outputs = {folder: proc.communicate(timeout=400) for folder, proc in procs.items()}
    assert procs["ref"].returncode == 0, outputs["ref"][1][-2000:]
    assert procs["killed"].returncode == -signal.SIGKILL, "training ended before it was killed"
    for folder in ("stopped", "ctrl_c"):
        out, err = outputs[folder]
        assert procs[folder].returncode == 128 + signal.SIGINT, err[-2000:]
        last = tmp_path / folder / "last.ckpt"
        assert f"interrupted: saved {last}" in out
        assert f"yoloz-train resume={last}" in out
        assert err.count("Ctrl-C: stopping after this training batch") == 1, err[-2000:]
        assert "Traceback" not in err and "internal error" not in err, err[-2000:]
    ref_step, ref_epoch, _ = steps_in(tmp_path / "ref" / "last.ckpt")
    per_epoch = ref_step // 2
    for folder in ("killed", "stopped", "ctrl_c"):
        last = tmp_path / folder / "last.ckpt"
        step_at_stop, epoch_at_stop, mid_epoch = steps_in(last)
        if folder == "ctrl_c":  # stopped in the second epoch
            assert per_epoch < step_at_stop < ref_step and epoch_at_stop == 1, steps_in(last)
            assert mid_epoch, folder
        else:
            assert step_at_stop < ref_step and mid_epoch and epoch_at_stop == 0, folder
        workers = ["workers=2"] if folder == "ctrl_c" else []
        resumed = run_cli(
            [f"resume={last}", *workers, f"hydra.run.dir={tmp_path / 'resume'}"], tmp_path
        )
        out, err = resumed.communicate(timeout=400)
        assert resumed.returncode == 0, err[-2000:]
        assert "not resumable" not in out + err, folder
        assert f"Results saved to {tmp_path / folder}" in out
        step, epoch, _ = steps_in(last)
        # Lightning's ModelCheckpoint also writes last.ckpt at the fit's end (epoch counted as
        # done) when the process saved no best.ckpt; the weights and step are what must match
        assert step == ref_step and epoch in (ref_epoch, ref_epoch + 1), (folder, step, epoch)
        assert same_weights(last, tmp_path / "ref" / "last.ckpt"), folder
    # nothing lost, nothing twice: the per-epoch rows of every run, and no stray run folder
    assert not (tmp_path / "resume").exists()
    for folder in folders:
        rows = list(csv.DictReader((tmp_path / folder / "metrics.csv").open()))
        val_epochs = [r["epoch"] for r in rows if r.get("val/map50") not in (None, "")]
        assert val_epochs == ["0", "1"], folder
        steps = [r["step"] for r in rows if r.get("train/loss") not in (None, "")]
        assert len(steps) == len(set(steps)) == ref_step, folder
        results_rows = list(csv.DictReader((tmp_path / folder / "results.csv").open()))
        assert [r["epoch"] for r in results_rows] == ["0", "1"], folder


@pytest.mark.slow
def test_sigint_before_the_first_step_stops_at_once_with_a_resumable_checkpoint(tmp_path, tiny):
    common = [*tiny, "trainer.max_epochs=1", "ckpt_every_n_steps=1000", "test_after_fit=false"]
    run_dir = tmp_path / "run"
    victim = run_cli([*common, "trainer.limit_val_batches=1", f"hydra.run.dir={run_dir}"], tmp_path)
    deadline = time.time() + 300
    while time.time() < deadline and victim.poll() is None:
        if (run_dir / "anchors.yaml").is_file():  # written at fit start, before the first step
            time.sleep(0.3)
            victim.send_signal(signal.SIGINT)
            break
        time.sleep(0.05)
    out, err = victim.communicate(timeout=120)
    assert victim.returncode != 0, "training ended before it could be interrupted"
    last = run_dir / "last.ckpt"
    assert last.is_file(), err[-2000:]
    assert f"yoloz-train resume={last}" in out
    assert steps_in(last)[0] < 7  # saved on the interruption, inside the first epoch
    resumed = run_cli([f"resume={last}", f"hydra.run.dir={tmp_path / 'resume'}"], tmp_path)
    out, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err[-2000:]
    assert steps_in(last)[0] == 7 and not steps_in(last)[2]  # the epoch (26 images / 4) is done
    assert [r["epoch"] for r in csv.DictReader((run_dir / "results.csv").open())] == ["0"]
    assert f"Results saved to {run_dir}" in out
    assert not (tmp_path / "resume").exists()


@pytest.mark.parametrize(
    ("argv", "multirun"),
    [
        (["-m", "model=yolov5_s,yoloz_s"], True),
        (["--multirun", "hydra/launcher=parallel", "seed=0,1"], True),
        (["model=yolov5_s,yoloz_s", "-m"], True),
        (["-m"], True),
        (["trainer.max_epochs=3"], False),
        ([], False),
        (["--cfg", "job", "hyp.lr0=0.02"], False),
    ],
)
def test_the_quickstart_overrides_keep_the_command_line_parseable(argv, multirun, monkeypatch):
    """Hydra's own parser accepts what yoloz-train passes it: `-m` anywhere on the line."""
    from hydra._internal.utils import get_args_parser

    import yoloz.cli.train as train_cli

    monkeypatch.setattr(train_cli, "cuda_available", lambda: False)
    arguments, note = train_cli.command_overrides(argv)
    args = get_args_parser().parse_args(arguments)
    assert bool(args.multirun) == multirun
    assert args.overrides[0] == "experiment=quickstart_cpu"
    assert (note is None) == any(a.startswith("model=") for a in argv)  # no banner: chosen
    user = [a for a in argv if "=" in a and not a.startswith("-")]
    if user:
        assert args.overrides[-len(user) :] == user


def test_a_failed_run_leaves_no_run_folder_and_keeps_a_users_folder(tmp_path, tiny):
    tiny = [arg for arg in tiny if not arg.startswith("data.synthetic.")]
    data = tmp_path / "data.yaml"
    data.write_text(
        f"path: {tmp_path / 'nowhere'}\ntrain: images/train\nval: images/val\nnames: [a]\n"
    )
    bad = tmp_path / "bad.ckpt"
    bad.write_text("not a checkpoint")
    for mistake, message in [
        (f"data={data}", "train path does not exist"),
        (f"resume={bad}", "bad.ckpt"),
    ]:
        done = run_cli([*tiny, mistake, "paths.runs_dir=runs"], tmp_path)
        out, err = done.communicate(timeout=300)
        assert done.returncode == 2 and message in err.strip().splitlines()[-1], err[-2000:]
        assert not [p for p in (tmp_path / "runs").rglob("*") if p.is_file()], mistake
    mine = tmp_path / "mine"
    (mine / ".hydra").mkdir(parents=True)
    (mine / "train.log").write_text("a log of mine\n")
    os.utime(mine / "train.log", (time.time() - 3600, time.time() - 3600))
    done = run_cli([*tiny, f"data={data}", f"hydra.run.dir={mine}"], tmp_path)
    assert done.wait(timeout=300) == 2
    assert "a log of mine" in (mine / "train.log").read_text()
