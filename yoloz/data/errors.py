"""Exceptions raised for bad datasets."""

from __future__ import annotations

from yoloz.errors import YolozError


class DatasetError(YolozError, ValueError):
    """A dataset cannot be used at all (missing file, empty split, bad class id...).

    The message always names the offending file and the problem, so command-line entry points
    can print ``str(error)`` on one line and exit with a non-zero status. A `YolozError` (an
    error the user can fix) and, as before, a `ValueError`.
    """
