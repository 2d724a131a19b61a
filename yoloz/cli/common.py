"""What the commands share: help, quiet output, one-line errors, failed sweep jobs, workers.

Commands import the package and this module only; the work itself lives in `yoloz.tasks`. The
command-line conveniences (``data=<file>.yaml``, ``slice=true``) are
`yoloz.config.normalise_overrides`, imported here for the commands; the quickstart choice of
``yoloz-train`` is `yoloz.tasks.api.quickstart_overrides`, which the Python API applies too.

A command answers ``--help``, a mistyped key or group option and a missing input file before it
imports PyTorch or Lightning (`print_help`, `check_command_line`, `check_input_files`): its
module imports them inside the task, after Hydra composed the config.
"""

from __future__ import annotations

import contextlib
import datetime
import functools
import io
import json
import logging
import multiprocessing
import os
import re
import sys
import textwrap
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from yoloz.config import (
    check_foreign_flags,
    check_group_keys,
    check_overrides,
    command_groups,
    command_keys,
    command_line_overrides,
    hydra_job,
    is_multirun,
    normalise_overrides,
    override_values,
    run_hydra,
)
from yoloz.errors import TRACEBACK_ENV, USER_ERRORS, CheckpointError, ConfigError, report_errors
from yoloz.quiet import quiet_expected_warnings

__all__ = [
    "FAILED_FILE",
    "check_command_line",
    "check_input_files",
    "fit_loader_workers_to_launcher",
    "is_multirun",
    "normalise_overrides",
    "print_help",
    "quiet_expected_warnings",
    "record_failed_job",
    "report_errors",
    "run_command_line",
]

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------ help


def wants_help(arguments: Sequence[str]) -> bool:
    """Whether a command line asks for the help (``-h`` or ``--help``)."""
    return any(a in ("-h", "--help") for a in arguments)


def _doc_parts(doc: str) -> tuple[str, list[str]]:
    """A command module's summary (its first line) and the lines of its ``Usage::`` block."""
    lines = doc.strip().splitlines()
    summary = lines[0].partition(": ")[2] or lines[0]
    usage: list[str] = []
    if "Usage::" in lines:
        for line in lines[lines.index("Usage::") + 1 :]:
            if line and not line.startswith(" "):
                break
            usage.append(line.strip())
    text = summary.replace("``", "")
    return text[:1].upper() + text[1:], [u for u in usage if u]


def _wrapped(label: str, items: Sequence[str], column: int, width: int = 80) -> list[str]:
    """``  label  a, b, c`` wrapped at ``width`` columns, the items from ``column`` on."""
    first = f"  {label}".ljust(column)
    return textwrap.wrap(
        ", ".join(items), width, initial_indent=first, subsequent_indent=" " * column
    )


def command_help(
    command: str,
    config_name: str,
    doc: str,
    extra_groups: Sequence[str] = (),
    multirun: bool = False,
) -> str:
    """The ``--help`` of a command: what it does, examples, its config groups and keys.

    Args:
        command: The program name (``yoloz-train``).
        config_name: Its primary config (``train``).
        doc: Its module docstring: the first line and the ``Usage::`` block are shown.
        extra_groups: Groups of Hydra's own that the command supports (``hydra/launcher``).
        multirun: Whether to show ``-m`` (sweeps).
    """
    summary, usage = _doc_parts(doc)
    groups = command_groups(config_name, extra_groups)
    line = f"usage: {command} {'[GROUP=OPTION ...] ' if groups else ''}[KEY=VALUE ...]"
    out = [f"{line} {'[-m] ' if multirun else ''}[--cfg job] [-h]", "", summary]
    if usage:
        out += ["", "examples:", *(f"  {text}" for text in usage)]
    if groups:
        column = max(len(group) for group in groups) + 4
        out += ["", "config groups (GROUP=OPTION):"]
        for group, options in groups.items():
            out += _wrapped(group, options, column)
    out += ["", f"keys (KEY=VALUE; defaults in conf/{config_name}.yaml; node.KEY for a node):"]
    out += textwrap.wrap(
        ", ".join(command_keys(config_name)), 80, initial_indent="  ", subsequent_indent="  "
    )
    if groups:
        out.append("  and a group's own keys as GROUP.KEY=VALUE")
    out += ["", "options:"]
    out.append("  -h, --help      this help")
    out.append("  --cfg job       print the config this command line composes, and exit")
    if multirun:
        out.append("  -m, --multirun  one job per value of a sweep (model=yolov5_n,yoloz_n)")
    out.append("  --hydra-help    Hydra's own options")
    return "\n".join(out)


def print_help(command: str, config_name: str, doc: str, **kwargs: Any) -> None:
    """Prints `command_help` on standard output and exits with status 0."""
    print(command_help(command, config_name, doc, **kwargs))
    sys.exit(0)


# ------------------------------------------------------------------------------ fast checks

#: Keys naming an input file or folder, and how a missing one is reported (the same words as
#: the task that reads it).
INPUT_FILES = {
    "ckpt": "checkpoint file not found",
    "resume": "checkpoint file not found",
    "init_from": "checkpoint file not found",
    "model_file": "no such model file or export folder",
    "source": "no such file or folder",
    "data.path": "data.yaml not found",
}
#: Values of those keys that name no file (``resume=last``, a webcam, a URL, a glob).
NOT_A_FILE = re.compile(r"^(last|\d+|[a-z]+://.*|.*[*?\[].*)$")


def check_command_line(config_name: str, arguments: Sequence[str]) -> None:
    """Checks keys, group options and input files of a command line, before any heavy import.

    One line and exit status 2 for the first mistake (`yoloz.config.check_foreign_flags`,
    `yoloz.config.check_overrides`,
    `yoloz.config.check_group_keys`, `check_input_files`).

    Args:
        config_name: The command's primary config.
        arguments: The command line after the program name, normalised
            (`yoloz.config.normalise_overrides`); Hydra's flags are told apart as Hydra does.
    """
    report_errors(check_foreign_flags)(config_name, arguments)
    overrides = command_line_overrides(arguments)
    report_errors(check_overrides)(config_name, overrides)
    report_errors(check_group_keys)(config_name, overrides)
    report_errors(check_input_files)(override_values(overrides))


def run_command_line(command: str, config_name: str, doc: str, task: Callable[[Any], None]) -> None:
    """The steps of a Hydra command: help, the fast checks, then ``task`` as a Hydra job.

    Args:
        command: The console script's name (``yoloz-test``), for the help.
        config_name: The command's primary config (``test`` for ``conf/test.yaml``).
        doc: The command module's docstring, for the help.
        task: The job; it receives the composed config.
    """
    arguments = normalise_overrides(sys.argv[1:])
    if wants_help(arguments):
        print_help(command, config_name, doc)
    check_command_line(config_name, arguments)
    quiet_expected_warnings()
    run_hydra(config_name, task, arguments)


def check_input_files(values: Mapping[str, Any]) -> None:
    """Raises a one-line error for an input file or folder (`INPUT_FILES`) that does not exist.

    Args:
        values: The dotted keys and values of a command line (`yoloz.config.override_values`).

    Raises:
        CheckpointError: For a missing checkpoint.
        ConfigError: For another missing input.
    """
    for key, problem in INPUT_FILES.items():
        value = values.get(key)
        if value is None or not isinstance(value, str | os.PathLike) or str(value) == "":
            continue
        text = str(value)
        if NOT_A_FILE.match(text):
            continue
        path = Path(text).expanduser()
        if path.exists():
            continue
        shown = path.resolve() if key == "data.path" else path
        error = CheckpointError if problem.startswith("checkpoint") else ConfigError
        raise error(f"{shown}: {problem}")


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


class LabelledLines(io.TextIOBase):
    """A text stream that starts each line it passes on with a label (``[#3] ``)."""

    def __init__(self, stream: Any, label: str) -> None:
        self.stream, self.label, self._at_line_start = stream, label, True

    def write(self, text: str) -> int:
        out = []
        for piece in text.splitlines(keepends=True):
            if self._at_line_start:
                out.append(self.label)
            out.append(piece)
            self._at_line_start = piece.endswith("\n")
        self.stream.write("".join(out))
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return False

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return getattr(self.stream, "encoding", "utf-8")


def label_parallel_job_output() -> None:
    """In a joblib sweep's job, starts every printed line with the job's number (``[#3] ``).

    The jobs of a parallel sweep print their headers, epoch lines and tables at the same time;
    the label ties each line to the job Hydra's launch list numbers. Other runs print as they
    are.
    """
    job = hydra_job()
    if job is None or not is_multirun() or "joblib" not in str(job.launcher.get("_target_")):
        return
    label = f"[#{job.job.num}] "
    for name in ("stdout", "stderr"):
        stream = getattr(sys, name)
        if not isinstance(stream, LabelledLines):
            setattr(sys, name, LabelledLines(stream, label))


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
