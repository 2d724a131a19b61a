"""What the commands print: fast help and errors, no Lightning noise, the progress output.

``--help`` and command-line mistakes are answered before PyTorch and Lightning load (checked in
subprocesses with ``-X importtime``); a fit prints none of Lightning's tips and expected
warnings, in the command's process and in a sweep's worker processes; the progress bar keeps
log lines off the bars on a terminal and prints one line per epoch elsewhere.
"""

from __future__ import annotations

import importlib.metadata
import io
import logging
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader, TensorDataset

from yoloz.callbacks import EpochProgressBar, ResultsCallback
from yoloz.cli.common import command_help
from yoloz.config import command_groups, group_options
from yoloz.quiet import EXPECTED_WARNINGS, LIGHTNING_INFO_LOGGERS

#: The console scripts of the installed package: name -> "module:function".
SCRIPTS = {
    ep.name: ep.value
    for ep in importlib.metadata.distribution("yoloz").entry_points
    if ep.group == "console_scripts"
}
HEAVY = ("torch", "lightning", "pytorch_lightning")

#: What a fit must not print: Lightning's expected warnings and its setup information lines.
NOISE = re.compile(
    "|".join(
        [
            *EXPECTED_WARNINGS,
            r"GPU available: ",
            r"TPU available: ",
            r"Tip: ",
            r"litlogger",
            r"tensorboardX",
            r"Trainer already configured with model summary callbacks",
        ]
    )
)


def run_script(name: str, *args: str, cwd: Path) -> tuple[subprocess.CompletedProcess, set[str]]:
    """Runs console script ``name`` as its wrapper does, under ``-X importtime``.

    Returns:
        The finished process (stderr without the import lines) and the top-level packages it
        imported.
    """
    module, _, function = SCRIPTS[name].partition(":")
    code = f"import sys; sys.argv[0] = {name!r}; from {module} import {function}; {function}()"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONWARNINGS", "YOLOZ_TRACEBACK")}
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", code, *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    imported = set()
    other = []
    for line in done.stderr.splitlines():
        if line.startswith("import time:"):
            imported.add(line.rsplit("|", 1)[-1].strip().split(".")[0])
        else:
            other.append(line)
    done.stderr = "\n".join(other)
    return done, imported


# ------------------------------------------------------------------------ help and errors


def test_every_console_script_is_checked():
    commands = {"yoloz-train", "yoloz-test", "yoloz-detect", "yoloz-export", "yoloz-report"}
    assert set(SCRIPTS) == commands


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help_answers_without_torch_or_lightning(name, tmp_path):
    done, imported = run_script(name, "--help", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith(f"usage: {name}"), done.stdout[:200]
    assert "yoloz" in imported  # the import lines were read
    assert not imported & set(HEAVY), sorted(imported & set(HEAVY))
    assert not list(tmp_path.iterdir())  # no run folder either


@pytest.mark.parametrize(
    ("name", "args", "message"),
    [
        ("yoloz-train", ["hpy.lr0=1"], "error: unknown key hpy; did you mean hyp?"),
        ("yoloz-train", ["model=yolov5_q"], "error: unknown option model=yolov5_q; did you mean"),
        ("yoloz-train", ["trainer.max_epoch=3"], "did you mean trainer.max_epochs"),
        ("yoloz-train", ["data=missing/data.yaml"], "data.yaml: data.yaml not found"),
        ("yoloz-test", ["ckpt=missing.ckpt"], "error: missing.ckpt: checkpoint file not found"),
        ("yoloz-test", [], "error: ckpt is required: yoloz-test ckpt=PATH"),
        ("yoloz-detect", ["ckpt=missing.ckpt", "source=a.jpg"], "checkpoint file not found"),
        ("yoloz-detect", [], "error: ckpt is required: yoloz-detect ckpt=PATH"),
        ("yoloz-export", ["model=yoloz_q"], "error: unknown option model=yoloz_q"),
        ("yoloz-report", [], "the following arguments are required"),
        # keys inside a config group's node
        (
            "yoloz-train",
            ["model.levls=[2,3]"],
            "unknown key model.levls; did you mean model.levels?",
        ),
        (
            "yoloz-train",
            ["data=yolo", "data.pth=x"],
            "unknown key data.pth; did you mean data.path?",
        ),
        ("yoloz-train", ["-m", "model=yolov5_n,yoloz_n", "model.levls=[2]"], "model.levels?"),
        ("yoloz-test", ["latency.images=10"], "did you mean latency.num_images?"),
        ("yoloz-test", ["slice.sise=640"], "unknown key slice.sise; did you mean slice.size?"),
        ("yoloz-detect", ["slice.sise=640"], "unknown key slice.sise; did you mean slice.size?"),
        # other trainers' keys and YOLOv5's flags
        ("yoloz-train", ["epochs=2"], "unknown key epochs; did you mean trainer.max_epochs=2?"),
        ("yoloz-train", ["latency_images=5"], "did you mean latency.num_images=5?"),
        ("yoloz-train", ["latency.images=5"], "did you mean latency.num_images?"),
        ("yoloz-train", ["--epochs", "2"], "--epochs is YOLOv5's flag; here: trainer.max_epochs=2"),
        ("yoloz-train", ["--img", "640"], "--img is YOLOv5's flag; here: img_size=640"),
        ("yoloz-train", ["--weights", "a.pt"], "--weights is YOLOv5's flag; here: init_from=a.pt"),
        ("yoloz-detect", ["--weights=a.pt"], "--weights is YOLOv5's flag; here: ckpt=a.pt"),
        ("yoloz-export", ["--include", "onnx"], "--include is YOLOv5's flag; here: format=onnx"),
    ],
)
def test_command_line_mistakes_answer_without_torch_or_lightning(name, args, message, tmp_path):
    done, imported = run_script(name, *args, cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert message in lines[-1] and "Traceback" not in done.stderr, done.stderr
    assert not imported & set(HEAVY), sorted(imported & set(HEAVY))


def test_help_lists_the_groups_of_the_command_with_their_choices():
    train = command_help("yoloz-train", "train", "``yoloz-train``: train.", ["hydra/launcher"])
    for group in ("model", "model/backbone", "data", "trainer", "experiment", "hparams_search"):
        assert re.search(rf"^  {re.escape(group)} +{group_options(group)[0]},", train, re.M)
    assert re.search(r"^  hydra/launcher +basic, joblib, parallel, slurm", train, re.M)
    assert re.search(r"^  model/multiples@model +deep_l", train, re.M)
    assert "Train." in train and "quickstart_cpu" in train and "schema" not in train
    assert max(len(line) for line in train.splitlines()) <= 80


@pytest.mark.parametrize("name", ["test", "detect", "export"])
def test_help_leaves_out_the_groups_a_command_does_not_compose(name):
    text = command_help(f"yoloz-{name}", name, f"``yoloz-{name}``: it.")
    for group in ("hparams_search", "experiment", "hydra/launcher", "logger", "callbacks"):
        assert f"  {group} " not in text, group
    assert ("  trainer " in text) == (name == "test")
    assert ("config groups" in text) == (name != "detect")
    assert ("yolov5_s" in text) == (name == "export")
    assert "[-m]" not in text and "--multirun" not in text


COMMAND_GROUPS = [
    (command, group)
    for command, extra in (("train", ["hydra/launcher"]), ("test", []), ("export", []))
    for group in command_groups(command, extra)
]


@pytest.mark.parametrize(("command", "group"), COMMAND_GROUPS)
def test_an_unknown_group_option_is_one_line_with_the_choices(command, group, run_command):
    first = group_options(group.partition("@")[0])[0]
    status, out, err = run_command(f"yoloz-{command}", f"{group}={first}x")
    assert status == 2, err
    (line,) = err.strip().splitlines()
    assert line.startswith(f"error: unknown option {group}={first}x; did you mean ")
    assert first in line.partition("did you mean ")[2].partition("?")[0].split(" or ")
    assert line.endswith(", ".join(group_options(group.partition("@")[0])))
    assert not out and not list(Path.cwd().iterdir())


@pytest.mark.parametrize(
    ("command", "override", "match"),
    [
        ("yoloz-train", "img_sise=320", "img_size"),
        ("yoloz-test", "conf_thrs=0.1", "conf_thres"),
        ("yoloz-detect", "sourse=a.jpg", "source"),
        ("yoloz-export", "formt=onnx", "format"),
    ],
)
def test_a_misspelled_key_is_one_line_for_every_command(command, override, match, run_command):
    status, out, err = run_command(command, override)
    assert status == 2, err
    key = override.partition("=")[0]
    (line,) = err.strip().splitlines()
    assert line.startswith(f"error: unknown key {key}; did you mean {match}")
    assert not out and not list(Path.cwd().iterdir())


# ------------------------------------------------------------------------ a fit's output


@pytest.fixture
def lightning_messages() -> Iterator[list[str]]:
    """The messages Lightning's info loggers emit while the test runs (a handler on each)."""
    seen: list[str] = []

    class Seen(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(record.getMessage())

    handler = Seen()
    for name in LIGHTNING_INFO_LOGGERS:
        logging.getLogger(name).addHandler(handler)
    yield seen
    for name in LIGHTNING_INFO_LOGGERS:
        logging.getLogger(name).removeHandler(handler)


def test_a_tiny_fit_prints_no_lightning_tips_or_expected_warnings(
    run_command, tiny_overrides, recwarn, lightning_messages
):
    status, out, err = run_command(
        "yoloz-train",
        *tiny_overrides,
        "data.synthetic.num_images=40",
        "trainer.max_epochs=1",
        "trainer.enable_model_summary=true",
        "latency.num_images=2",
        "latency.warmup=1",
    )
    seen = lightning_messages
    assert status == 0, err
    assert any("`Trainer.fit` stopped" in message for message in seen)  # the handler listens
    noisy = [m for m in seen if NOISE.search(m)]
    noisy += [line for line in (out + err).splitlines() if NOISE.search(line)]
    noisy += [str(w.message) for w in recwarn if NOISE.search(str(w.message))]
    assert not noisy, noisy


@pytest.mark.skipif(
    importlib.util.find_spec("hydra_plugins.hydra_joblib_launcher") is None,
    reason="hydra-joblib-launcher missing: pip install -e '.[sweeps]'",
)
@pytest.mark.slow  # a two-job joblib sweep: each worker process imports torch and trains
def test_sweep_worker_processes_print_no_expected_warnings(tmp_path, tiny_overrides):
    args = [
        *tiny_overrides,
        "experiment=none",
        "data.synthetic.num_images=40",
        "trainer.max_epochs=1",
        "trainer.limit_train_batches=1",
        "trainer.limit_val_batches=1",
        "test_after_fit=false",
        "hydra/launcher=parallel",
        "seed=0,1",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
    ]
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONWARNINGS", "YOLOZ_TRACEBACK")}
    done = subprocess.run(
        [sys.executable, "-m", "yoloz.cli.train", "-m", *args],
        cwd=tmp_path,
        env={**env, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=400,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert all((tmp_path / "sweep" / job / "best.ckpt").is_file() for job in ("0", "1"))
    noisy = [line for line in (done.stdout + done.stderr).splitlines() if NOISE.search(line)]
    assert not noisy, noisy


# ------------------------------------------------------------------------ the progress bar


class ToyModule(L.LightningModule):
    """Logs ``train/loss`` on the bar; logs one line through the console log mid-epoch."""

    def __init__(self) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)

    def training_step(self, batch, batch_idx):
        loss = self.layer(batch[0]).pow(2).mean()
        self.log("train/loss", loss, prog_bar=True)
        if batch_idx == 1:
            logging.getLogger("yoloz.test").warning("a log line in epoch %d", self.current_epoch)
        return loss

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", self.layer(batch[0]).pow(2).mean(), prog_bar=True)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def loader() -> DataLoader:
    return DataLoader(TensorDataset(torch.randn(12, 2)), batch_size=4)


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def fit_toy(tmp_path: Path, monkeypatch, stdout: io.StringIO) -> str:
    """Two epochs of `ToyModule` with `EpochProgressBar` and `ResultsCallback`, a console log
    handler on ``stdout``; returns what was written there."""
    monkeypatch.setattr(sys, "stdout", stdout)
    handler = logging.StreamHandler(sys.stdout)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        trainer = L.Trainer(
            max_epochs=2,
            callbacks=[EpochProgressBar(), ResultsCallback(tmp_path, plot=False)],
            logger=False,
            enable_checkpointing=False,
            enable_model_summary=False,
            default_root_dir=tmp_path,
            accelerator="cpu",
        )
        trainer.fit(ToyModule(), loader(), loader())
    finally:
        root.removeHandler(handler)
    assert handler.stream is stdout  # given back after the fit
    return stdout.getvalue()


def test_without_a_terminal_each_epoch_is_one_plain_line(tmp_path, monkeypatch):
    text = fit_toy(tmp_path, monkeypatch, io.StringIO())
    assert "\r" not in text and "%|" not in text and "it/s" not in text
    lines = text.splitlines()
    epochs = [line for line in lines if line.startswith("Epoch ")]
    assert len(epochs) == 2, text
    for k, line in enumerate(epochs, start=1):
        assert re.fullmatch(
            rf"Epoch {k}/2: train/loss [\d.e-]+, val/loss [\d.e-]+, val mAP@0\.5 -, .*, "
            r"\d+\.\d s",
            line,
        ), line
    assert lines.count("a log line in epoch 0") == lines.count("a log line in epoch 1") == 1


def test_on_a_terminal_log_lines_are_written_above_the_bars(tmp_path, monkeypatch):
    text = fit_toy(tmp_path, monkeypatch, Terminal())
    assert "Epoch 1/2:" in text and "%|" in text  # the bars are drawn
    for line in ("a log line in epoch 0", "a log line in epoch 1", "Epoch 1/2: val mAP@0.5"):
        at = text.index(line)
        # At the start of a line (after a return, a newline or a cursor move), not after a bar.
        assert re.search(r"(\r|\n|\x1b\[A)$", text[:at]), repr(text[at - 80 : at])


def test_plain_can_be_chosen_whatever_the_output(tmp_path, monkeypatch):
    bar = EpochProgressBar(plain=True)
    monkeypatch.setattr(sys, "stdout", Terminal())
    assert bar.is_plain and not EpochProgressBar(plain=False).is_plain
    assert not EpochProgressBar().is_plain  # a terminal: bars


def test_the_python_api_is_as_quiet_as_the_command_and_restores_the_filters(
    tmp_path, tiny_overrides, capfd, lightning_messages
):
    import warnings

    from yoloz.tasks.api import train_from_overrides

    filters = list(warnings.filters)
    logger_filters = {n: list(logging.getLogger(n).filters) for n in LIGHTNING_INFO_LOGGERS}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train_from_overrides(
            [
                *tiny_overrides,
                "data.synthetic.num_images=40",
                "+trainer.max_steps=2",
                "trainer.limit_val_batches=1",
                "test_after_fit=false",
            ],
            output_dir=tmp_path / "run",
        )
    seen = lightning_messages
    out, err = capfd.readouterr()
    noisy = [m for m in seen if NOISE.search(m)]
    noisy += [line for line in (out + err).splitlines() if NOISE.search(line)]
    noisy += [str(w.message) for w in caught if NOISE.search(str(w.message))]
    assert not noisy, noisy
    assert any("`Trainer.fit` stopped" in message for message in seen)
    assert warnings.filters[: len(filters)] == filters or warnings.filters == filters
    assert {n: list(logging.getLogger(n).filters) for n in LIGHTNING_INFO_LOGGERS} == (
        logger_filters
    )
