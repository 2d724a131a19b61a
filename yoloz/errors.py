"""Exception types for problems a user can fix (bad files, bad configs, bad checkpoints).

Command-line entry points print these as one line and exit non-zero; anything else is a bug
and is reported as such. Subclasses elsewhere: `yoloz.data.DatasetError` (also a ValueError),
`yoloz.module.NonFiniteLossError`, `yoloz.inference.SourceError`.
"""

from __future__ import annotations

import difflib
import functools
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

#: Set to show the traceback instead of the one-line message.
TRACEBACK_ENV = "YOLOZ_TRACEBACK"


class YolozError(Exception):
    """Base class of errors caused by user input rather than by a bug."""


class ConfigError(YolozError, ValueError):
    """A configuration value is missing, unknown or inconsistent."""


class CheckpointError(YolozError):
    """A checkpoint file is missing, unreadable, unsafe, or not a yoloz checkpoint."""


class InstallError(YolozError):
    """The installed packages do not work together (a torchvision built for another torch)."""


#: What a torchvision built for another torch says on import.
TORCHVISION_MISMATCH = "operator torchvision::nms does not exist"


def installed_version(package: str) -> str:
    """A distribution's installed version, read without importing it (``"not installed"``)."""
    from importlib import metadata

    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def broken_install_error(exc: BaseException) -> InstallError | None:
    """The one-line `InstallError` for an exception a broken torch/torchvision pair raises."""
    if TORCHVISION_MISMATCH not in str(exc):
        return None
    torch, vision = installed_version("torch"), installed_version("torchvision")
    return InstallError(
        f"torchvision {vision} does not work with torch {torch} ({TORCHVISION_MISMATCH}): "
        "install the torchvision release built for this torch, e.g. "
        f"pip install torch=={torch.split('+')[0]} torchvision (or reinstall both together)"
    )


#: Errors a user can fix: ours, and the file-system errors of a bad path.
USER_ERRORS: tuple[type[BaseException], ...] = (
    YolozError,
    FileNotFoundError,
    IsADirectoryError,
    NotADirectoryError,
    PermissionError,
)


def report_errors(fn: F) -> F:
    """Turns exceptions escaping a command or tool into one line on stderr and a non-zero exit.

    Errors a user can fix (`USER_ERRORS`) exit with status 2; anything else is reported as an
    internal error with status 1. Setting ``YOLOZ_TRACEBACK=1`` re-raises so the full traceback
    is shown.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - the whole point is a clean last line
            if os.environ.get(TRACEBACK_ENV):
                raise
            exc = broken_install_error(exc) or exc
            user_error = isinstance(exc, USER_ERRORS)
            prefix = "error" if user_error else f"internal error ({type(exc).__name__})"
            hint = "" if user_error else f" (set {TRACEBACK_ENV}=1 for the traceback)"
            print(f"{prefix}: {exc}{hint}", file=sys.stderr)
            sys.exit(2 if user_error else 1)

    return wrapper  # type: ignore[return-value]


def unknown_key_error(path: str, key: str, choices: Sequence[str]) -> ConfigError:
    """``unknown key hyp.mosiac; did you mean hyp.mosaic?`` (or the list of keys).

    Close matches are difflib's, then the keys ``key`` begins (``iou`` -> ``iou_thres``).
    An empty ``path`` is the top level of the config (``unknown key img_sise; did you mean
    img_size?``).
    """
    close = difflib.get_close_matches(key, choices, n=3)
    prefixed = [c for c in choices if len(key) > 1 and c.startswith(key) and c not in close]
    prefix = f"{path}." if path else ""
    matches = [f"{prefix}{m}" for m in [*close, *prefixed][:3]]
    if matches:
        hint = matches[0] if len(matches) == 1 else f"{', '.join(matches[:-1])} or {matches[-1]}"
        return ConfigError(f"unknown key {prefix}{key}; did you mean {hint}?")
    where = path or "the config"
    return ConfigError(f"unknown key {prefix}{key}; {where} has: {', '.join(sorted(choices))}")
