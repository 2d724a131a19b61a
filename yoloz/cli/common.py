"""What the commands share: quiet warnings, one-line errors, failed sweep jobs, loader workers.

Commands import the package and this module only; the work itself lives in `yoloz.tasks`. The
command-line conveniences (``data=<file>.yaml``, ``slice=true``) are
`yoloz.config.normalise_overrides`, imported here for the commands; the quickstart choice of
``yoloz-train`` is `yoloz.tasks.api.quickstart_overrides`, which the Python API applies too.
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import json
import logging
import multiprocessing
import os
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from yoloz.config import hydra_job, is_multirun, normalise_overrides
from yoloz.errors import TRACEBACK_ENV, USER_ERRORS, report_errors

__all__ = [
    "FAILED_FILE",
    "fit_loader_workers_to_launcher",
    "is_multirun",
    "normalise_overrides",
    "quiet_expected_warnings",
    "record_failed_job",
    "report_errors",
]

log = logging.getLogger(__name__)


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


# ------------------------------------------------------------------------------ sweeps

#: The file, in the sweep folder and in the failed job's folder, that lists the failed jobs.
FAILED_FILE = "failed.json"


def error_line(exc: BaseException) -> tuple[str, int]:
    """The one line and exit status `yoloz.errors.report_errors` gives an exception."""
    if isinstance(exc, USER_ERRORS):
        return f"error: {exc}", 2
    return f"internal error ({type(exc).__name__}): {exc}", 1


def record_failed_job(fn: Callable[..., Any], default: Any = None) -> Callable[..., Any]:
    """Wraps a sweep job so that its failure is recorded and the sweep goes on.

    An exception escaping ``fn`` is printed as one line on stderr (and logged) and appended,
    with the job's number, overrides and folder, to ``failed.json`` in the sweep folder (a JSON
    list, updated under a lock so parallel jobs may fail together) and written alone to
    ``failed.json`` in the job's folder; the job then returns ``default`` (None: the Optuna
    sweeper tells Optuna the trial failed and goes on). With ``YOLOZ_TRACEBACK=1`` the error is
    recorded and re-raised, so the sweep stops with the traceback. Ctrl-C and ``sys.exit``
    (Lightning exits after a SIGINT or SIGTERM) still end the sweep.

    Args:
        fn: The task of a Hydra job.
        default: What a failed job returns.
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - one failed job, not the sweep
            line, status = error_line(exc)
            print(line, file=sys.stderr)
            _write_failure(line, status)
            if os.environ.get(TRACEBACK_ENV):
                raise
            return default

    return wrapper


def _write_failure(line: str, status: int) -> None:
    hydra_cfg = hydra_job()
    job_dir = Path(hydra_cfg.runtime.output_dir)
    entry = {
        "job": int(hydra_cfg.job.num),
        "overrides": list(hydra_cfg.overrides.task),
        "error": line,
        "status": status,
        "job_dir": str(job_dir),
        "time": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    job_dir.mkdir(parents=True, exist_ok=True)
    (job_dir / FAILED_FILE).write_text(json.dumps([entry], indent=2) + "\n")
    sweep_dir = Path(hydra_cfg.sweep.dir)
    sweep_dir.mkdir(parents=True, exist_ok=True)
    with _locked(sweep_dir / f".{FAILED_FILE}.lock"):
        path = sweep_dir / FAILED_FILE
        try:
            entries = json.loads(path.read_text()) if path.is_file() else []
        except ValueError:
            entries = []
        entries = [e for e in entries if e.get("job") != entry["job"]] + [entry]
        entries.sort(key=lambda e: e.get("job", 0))
        tmp = path.with_name(f".{FAILED_FILE}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(entries, indent=2) + "\n")
        tmp.replace(path)
    log.error("job %d failed (%s): recorded in %s", entry["job"], line, sweep_dir / FAILED_FILE)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive ``flock`` on a lock file (no lock where ``fcntl`` is missing)."""
    with path.open("a") as handle:  # closing releases the lock
        try:
            import fcntl

            fcntl.flock(handle, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover - Windows
            pass
        yield


def fit_loader_workers_to_launcher() -> None:
    """Lets DataLoader workers start inside a joblib (loky) launcher's job process.

    Loky's worker processes make ``loky`` the default start method, and DataLoader workers
    started that way must pickle the dataset and its transforms, which fails. Where the
    platform forks (Linux), the job switches back to ``fork``, the start method DataLoader
    workers use in a plain run; elsewhere it warns that ``workers=0`` is needed.
    """
    if multiprocessing.get_start_method(allow_none=True) != "loky":
        return
    if "fork" in multiprocessing.get_all_start_methods():
        multiprocessing.set_start_method("fork", force=True)
        log.info("joblib launcher: DataLoader workers start with 'fork' in this job process")
    else:  # pragma: no cover - macOS/Windows
        log.warning("joblib launcher: DataLoader workers cannot start here; give workers=0")
