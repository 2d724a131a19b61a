"""What the commands share: command-line conveniences, the quickstart choice, quiet warnings.

Commands import the package and this module only; the work itself lives in `yoloz.tasks`.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from pathlib import Path

from yoloz.errors import report_errors

__all__ = [
    "normalise_overrides",
    "quickstart_overrides",
    "quiet_expected_warnings",
    "report_errors",
]

DATA_FILE_SUFFIXES = (".yaml", ".yml")

DATA_FILE_OPTION = "yolo"

DATA_FILE_KEY = "path"


def normalise_overrides(overrides: Sequence[str]) -> list[str]:
    """Rewrites command-line conveniences into plain Hydra overrides.

    ``data=<path>.yaml`` (or any existing file) becomes ``data=yolo data.path=<absolute path>``;
    everything else passes through unchanged.

    Args:
        overrides: Command-line arguments after the program name.

    Returns:
        The overrides Hydra receives.
    """
    out: list[str] = []
    for arg in overrides:
        key, sep, value = arg.partition("=")
        if sep and key in ("data", "+data") and _looks_like_file(value):
            path = Path(value).expanduser()
            out.append(f"data={DATA_FILE_OPTION}")
            out.append(f"data.{DATA_FILE_KEY}={_quote(str(path.resolve()))}")
        else:
            out.append(arg)
    return out


def _looks_like_file(value: str) -> bool:
    return value.lower().endswith(DATA_FILE_SUFFIXES) or (
        ("/" in value or os.sep in value) and Path(value).expanduser().is_file()
    )


def _quote(value: str) -> str:
    """Quotes a value for Hydra's override grammar when it holds special characters."""
    if any(c in value for c in " ,=[]{}()'\"\\:$"):
        escaped = value.replace("\\", "\\\\").replace("'", "\\'")
        return f"'{escaped}'"
    return value


#: Override keys that make a run something other than the quickstart.
NOT_QUICKSTART = ("experiment", "hparams_search", "resume")


def _keys(overrides: Sequence[str]) -> set[str]:
    return {arg.partition("=")[0].lstrip("+~") for arg in overrides}


def quickstart_overrides(overrides: Sequence[str], on_gpu: bool) -> tuple[list[str], str | None]:
    """The machine-sized quickstart choice for a ``yoloz-train`` command line.

    Without ``experiment=``, ``hparams_search=`` or ``resume=``, the run is the quickstart: the
    overlay ``experiment=quickstart_gpu`` (``yoloz_s`` at 640, YOLOv5's recipe) on a CUDA
    machine, ``experiment=quickstart_cpu`` (``yoloz_n`` at 256, AdamW, 36 epochs) elsewhere,
    and that model unless ``model=`` is given. The choice is made here, by the command, rather
    than by a resolver in the defaults list, so the config file composes the same everywhere
    and the command can say what it chose.

    Args:
        overrides: The command line's overrides.
        on_gpu: Whether a CUDA device is present.

    Returns:
        The overrides to add (before the user's) and a line telling the choice (None when the
        command line already chose).
    """
    keys = _keys(overrides)
    if keys & set(NOT_QUICKSTART):
        return [], None
    machine, model = ("gpu", "yoloz_s") if on_gpu else ("cpu", "yoloz_n")
    extra = [f"experiment=quickstart_{machine}"]
    if "model" not in keys:
        extra.append(f"model={model}")
    where = "a CUDA device" if on_gpu else "no CUDA device"
    return extra, (
        f"yoloz-train: {where}, so the quickstart: {' '.join(extra)} "
        "(give experiment=... or model=... to choose; experiment=none is the plain recipe)"
    )


def quiet_expected_warnings() -> None:
    """Silences Lightning warnings that are expected by design in yoloz runs.

    - the EMA model stays in eval mode inside the training module;
    - manual optimisation (gradient accumulation that ramps during warm-up) with checkpointing;
    - the size-binned mAP is already gathered across ranks, so Lightning's advice to sync the
      logged value again does not apply.

    Entry points call it; importing the package changes no warning filter.
    """
    warnings.filterwarnings("ignore", message=r"Found \d+ module\(s\) in eval mode")
    warnings.filterwarnings("ignore", message=r"Using ModelCheckpoint with manual optimization")
    warnings.filterwarnings("ignore", message=r"It is recommended to use `self\.log\('(val|test)/")
