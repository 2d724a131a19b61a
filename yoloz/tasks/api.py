"""The Python API of training: the config ``yoloz-train`` composes, the run, the sweep metric.

`compose_config` composes the training config exactly as the command line does (the
``data=<file>.yaml`` shorthand and the machine's quickstart included), `train_from_overrides`
trains with it (`yoloz.tasks.train.train`), and `optimized_metric` reads the value a sweep
optimises from what the run returned. ``yoloz-train`` is a thin face over these.

Usage::

    from yoloz.tasks.api import train_from_overrides

    result = train_from_overrides(["model=yolov5_n", "trainer.max_epochs=3"], "runs/x")
"""

from __future__ import annotations

import datetime
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, open_dict

from yoloz.checkpoint import load_checkpoint_file
from yoloz.config import compose, cuda_available, normalise_overrides
from yoloz.errors import ConfigError
from yoloz.quiet import expected_output_quieted
from yoloz.tasks.train import train

__all__ = [
    "CONFIG_NAME",
    "TEST_PREFIX",
    "compose_config",
    "optimized_metric",
    "quickstart_overrides",
    "train_from_overrides",
    "train_overrides",
]

log = logging.getLogger(__name__)

#: The primary config of training (``conf/train.yaml``).
CONFIG_NAME = "train"

#: Prefix of ``optimized_metric`` values read from the test results of ``best.ckpt``.
TEST_PREFIX = "test/"

#: Override keys that make a run something other than the quickstart.
NOT_QUICKSTART = ("experiment", "hparams_search", "resume")

#: The quickstart's expected duration per machine, as the README measured it (CPU: 8 min 52 s on
#: an idle 2-core machine; the GPU quickstart has not been timed yet).
QUICKSTART_DURATION = {"cpu": "about 9 minutes on a 2-core CPU", "gpu": "not yet measured"}


def _keys(overrides: Sequence[str]) -> set[str]:
    return {arg.partition("=")[0].lstrip("+~") for arg in overrides}


def quickstart_overrides(overrides: Sequence[str], on_gpu: bool) -> tuple[list[str], str | None]:
    """The machine-sized quickstart choice for a ``yoloz-train`` command line.

    Without ``experiment=``, ``hparams_search=`` or ``resume=``, the run is the quickstart: the
    overlay ``experiment=quickstart_gpu`` (``yoloz_s`` at 640, YOLOv5's recipe) on a CUDA
    machine, ``experiment=quickstart_cpu`` (``yoloz_n`` at 256, AdamW, 36 epochs) elsewhere,
    and that model unless ``model=`` is given. The choice is made here, by the caller of the
    composition, rather than by a resolver in the defaults list, so the config file composes the
    same everywhere and the command can say what it chose.

    Args:
        overrides: The command line's overrides.
        on_gpu: Whether a CUDA device is present.

    Returns:
        The overrides to add (before the user's) and a line telling the choice and the
        quickstart's expected duration (None when the command line chose its model or
        experiment: the quickstart's recipe still applies to a chosen model, and the run's
        header line names the model, input size, batch and epochs).
    """
    keys = _keys(overrides)
    if keys & set(NOT_QUICKSTART):
        return [], None
    machine, model = ("gpu", "yoloz_s") if on_gpu else ("cpu", "yoloz_n")
    extra = [f"experiment=quickstart_{machine}"]
    if "model" not in keys:
        extra.append(f"model={model}")
    if "model" in keys:  # the user chose the model: the recipe applies without the banner
        return extra, None
    where = "a CUDA device" if on_gpu else "no CUDA device"
    duration = QUICKSTART_DURATION[machine]
    return extra, (
        f"yoloz-train: {where}, so the quickstart: {' '.join(extra)}, expected duration "
        f"{duration} (give experiment=... or model=... to choose; experiment=none is the "
        "plain recipe)"
    )


def train_overrides(arguments: Sequence[str], on_gpu: bool) -> tuple[list[str], str | None]:
    """The overrides a ``yoloz-train`` line stands for, and the quickstart note.

    The arguments are normalised (`yoloz.config.normalise_overrides`) and the quickstart's
    overrides (`quickstart_overrides`) go right before the first override (after flags such as
    ``-m``), or at the end: Hydra's parser takes the overrides as one run of positionals, so
    overrides on both sides of a flag are an error ("unrecognized arguments").

    Args:
        arguments: Command-line arguments after the program name, or plain overrides.
        on_gpu: Whether a CUDA device is present (it picks the quickstart).

    Returns:
        The arguments to compose (or to hand to Hydra) and the note naming the quickstart
        (None when the arguments already chose).
    """
    overrides = normalise_overrides(list(arguments))
    extra, note = quickstart_overrides([a for a in overrides if not a.startswith("-")], on_gpu)
    first = next(
        (i for i, a in enumerate(overrides) if "=" in a and not a.startswith("-")), len(overrides)
    )
    return [*overrides[:first], *extra, *overrides[first:]], note


def compose_config(
    overrides: Sequence[str] = (), output_dir: str | Path | None = None
) -> DictConfig:
    """Composes the training config as ``yoloz-train`` does (no command line, no chdir).

    Args:
        overrides: Hydra overrides, as on the command line (``data=<file>.yaml`` allowed; the
            machine's quickstart applies as on the command line).
        output_dir: Run folder; default ``<paths.runs_dir>/<date>_<time>``.

    Returns:
        The composed config with ``paths.output_dir`` set.
    """
    cfg = compose(CONFIG_NAME, train_overrides(overrides, cuda_available())[0])
    with open_dict(cfg):
        if output_dir is None:
            stamp = datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
            output_dir = Path(cfg.paths.runs_dir) / stamp
        cfg.paths.output_dir = str(output_dir)
    return cfg


def train_from_overrides(
    overrides: Sequence[str] = (), output_dir: str | Path | None = None
) -> dict[str, Any]:
    """Python API: composes the config like ``yoloz-train`` and trains.

    Args:
        overrides: Hydra overrides, e.g. ``["model=yolov5_n", "trainer.max_epochs=3"]``.
        output_dir: Run folder (default: a new timestamped folder under ``runs/train``).

    Returns:
        See `yoloz.tasks.train.train`.

    Lightning's tips and the warnings a yoloz run expects are silenced during the call, as
    the command silences them (`yoloz.quiet`).
    """
    with expected_output_quieted():
        return train(compose_config(overrides, output_dir), normalise_overrides(list(overrides)))


def optimized_metric(name: str | None, result: dict[str, Any]) -> float | None:
    """The value of the metric a sweep optimises, from what `yoloz.tasks.train.train` returned.

    Args:
        name: ``optimized_metric`` of the config: the monitored metric of ``best.ckpt``
            (``val/map50`` by default: its best value, stored in the checkpoint by
            ``ModelCheckpoint``), ``test/<key>`` for a key of the test results of ``best.ckpt``
            (``test/map50``, ``test/map50_small``, ...), or None for no metric.
        result: The dict `yoloz.tasks.train.train` returned.

    Returns:
        The value as a float, or None when ``name`` is None or the run has no validated
        checkpoint or no test (the Optuna sweeper counts None as a failed trial; NaN would
        stop it).

    Raises:
        ConfigError: When ``name`` is neither the checkpoint's monitor nor a test result key.
    """
    if not name:
        return None
    name = str(name)
    if name.startswith(TEST_PREFIX):
        return _test_metric(name, result)
    return _monitored_metric(name, result)


def _test_metric(name: str, result: dict[str, Any]) -> float | None:
    """``test/<key>``: a number of the test results of ``best.ckpt``."""
    metrics = (result.get("results") or {}).get("metrics") or {}
    if not metrics:
        log.warning("optimized_metric=%s: no test results (test_after_fit=false?)", name)
        return None
    value = metrics.get(name[len(TEST_PREFIX) :])
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        numeric = sorted(k for k, v in metrics.items() if isinstance(v, (int, float)))
        raise ConfigError(
            f"optimized_metric={name}: no such test metric; the test results have "
            + ", ".join(f"{TEST_PREFIX}{k}" for k in numeric)
        )
    return float(value)


def _monitored_metric(name: str, result: dict[str, Any]) -> float | None:
    """The best score ``best.ckpt``'s checkpoint callback stored for the metric ``name``."""
    best = result.get("best_ckpt")
    if not best:
        log.warning("optimized_metric=%s: no best.ckpt (no validation ran)", name)
        return None
    states = load_checkpoint_file(best).get("callbacks") or {}
    monitors = []
    for state in states.values():
        if isinstance(state, dict) and state.get("monitor"):
            monitors.append(str(state["monitor"]))
            if state["monitor"] == name and state.get("best_model_score") is not None:
                return float(state["best_model_score"])
    raise ConfigError(
        f"optimized_metric={name}: best.ckpt is chosen by {', '.join(monitors) or 'no metric'}; "
        f"name that, or a test metric ({TEST_PREFIX}map50, {TEST_PREFIX}map50_small, ...)"
    )
