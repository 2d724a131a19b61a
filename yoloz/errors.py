"""Exception types for problems a user can fix (bad files, bad configs, bad checkpoints).

Command-line entry points print these as one line and exit non-zero; anything else is a bug
and is reported as such. Subclasses elsewhere: `yoloz.data.DatasetError` (also a ValueError),
`yoloz.module.NonFiniteLossError`, `yoloz.inference.SourceError`.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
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
            user_error = isinstance(exc, USER_ERRORS)
            prefix = "error" if user_error else f"internal error ({type(exc).__name__})"
            hint = "" if user_error else f" (set {TRACEBACK_ENV}=1 for the traceback)"
            print(f"{prefix}: {exc}{hint}", file=sys.stderr)
            sys.exit(2 if user_error else 1)

    return wrapper  # type: ignore[return-value]
