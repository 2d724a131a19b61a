"""Finds the ``results.json`` files of finished runs and reads each into a :class:`Run`.

``yoloz-train`` (after fit) and ``yoloz-test`` write ``results.json`` into their run folder
(see `yoloz.cli.common.run_test`): the resolved training config under ``config``, every
metric under ``metrics``, the batch-1 latency figures under ``latency``, and ``params``,
``gflops``, ``img_size``, and what the registered metrics that ran publish about their keys
under ``metric_keys`` (their figures are read beside the built-in ones). A Hydra multirun puts
one such folder per job under ``multirun/DATE/TIME/N``; the study tool copies finished runs to
``reports/<study>/runs/<job>``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from yoloz.checkpoint import read_anchors_yaml
from yoloz.classes import default_class_subset
from yoloz.errors import ConfigError, YolozError
from yoloz.metrics.keys import (
    MAP,
    MAP50,
    MAP50_BY_SIZE,
    MAP50_BY_SIZE_INPUT,
    MAP50_SMALL,
    MAP50_SMALL_SUBSET,
    MAP50_SUBSET,
    MetricKey,
    metric_keys_from_plain,
)
from yoloz.metrics.keys import METRIC_KEYS as PUBLISHED_KEYS_ENTRY
from yoloz.provenance import training_fingerprint

RESULTS_FILE = "results.json"
#: A sweep's record of its failed jobs (written by ``yoloz-train``'s sweep jobs): a JSON list of
#: ``{"job", "overrides", "status", "error", "job_dir", "time"}``, in the sweep folder and alone
#: in the failed job's folder.
FAILED_FILE = "failed.json"

# Figures taken from results.json ``metrics`` (all classes unless the name says ``subset``),
# named by `yoloz.metrics.keys`. ``map50_<size>_input`` bin objects by their size in
# network-input pixels (newer files only).
METRIC_KEYS = (
    MAP50,
    *MAP50_BY_SIZE,
    *MAP50_BY_SIZE_INPUT,
    MAP50_SUBSET,
    MAP50_SMALL_SUBSET,
    MAP,
)
REQUIRED_METRICS = (MAP50, MAP50_SMALL)
#: Median batch-1 latency (ms) of the forward pass alone (re-timed when ``latency.json`` is
#: there), and of decode, forward and NMS: the latter always the run's own test-step figure,
#: measured under whatever else shared the machine, and named so in every CSV.
LATENCY_INFERENCE = "latency_inference_ms"
LATENCY_TOTAL = "latency_total_in_run_ms"
# Every numeric figure of a run, in the order of the per-run CSV.
VALUE_KEYS = (
    "img_size",
    "epochs",
    "seed",
    *METRIC_KEYS,
    LATENCY_INFERENCE,
    LATENCY_TOTAL,
    "params",
    "gflops",
)
# Keys of results.json ``latency`` holding the median batch-1 total, newest first.
TOTAL_LATENCY_KEYS = ("latency_ms", "total_ms_median", "total_median_ms")


class ReportError(YolozError):
    """A root, run folder or results file cannot be used for the report.

    The message starts with the offending path: ``<path>: <problem>``.
    """


@dataclass(frozen=True)
class Run:
    """One finished run, as read from its ``results.json``.

    Attributes:
        path: The results file.
        name: The run folder relative to the root it was found under (its folder name for a
            root that is the run folder or the file itself), POSIX separators.
        model: The resolved model config (``config.model``).
        config: The resolved training config (empty when the file has none).
        lr0: ``config.hyp.lr0``, None when absent.
        values: Every figure of :data:`VALUE_KEYS` as a float, NaN when missing (COCO's -1,
            "no objects in this bin", is missing too), then those of `metric_keys`.
        variant: The variant name (set by `yoloz.report.variants.name_runs`).
        scale: The scale letter (``n`` .. ``x``, ``?`` for non-standard multiples).
        fingerprint: The training fingerprint (`yoloz.provenance.training_fingerprint`): from
            the file's ``provenance``, else computed from its config ("" without one).
        commit: The code's git commit (``+dirty`` when the checkout had changes), else the
            yoloz version, "" when unknown.
        latency_under_load: The latency was measured while other processes used the cores
            (``under_load`` of the latency record, `yoloz.host.HostLoad`).
        latency_source: ``"retimed"`` (``latency.json`` beside the results: all runs timed
            together), ``"in-run"`` (the test after training; other work may share the
            cores) or ``""`` without a latency.
        pool_key: What the run trained, for pooling runs of one training under one name: the
            training fingerprint of its config (today's rules) with the model's anchors
            replaced by those it trained with (``anchors.yaml``), so a variant whose fitted
            anchors equal another's auto-anchored ones pools with it ("" without a config).
        subset_names: The class subset of the ``*_subset`` figures (e.g. yellow, blue).
        metric_keys: The keys the run's registered metrics published (``metric_keys`` of its
            ``results.json``), whose figures `values` holds after the built-in ones.
    """

    path: Path
    name: str
    model: Mapping[str, Any]
    config: Mapping[str, Any]
    lr0: float | None
    values: Mapping[str, float] = field(default_factory=dict)
    variant: str = ""
    scale: str = ""
    fingerprint: str = ""
    commit: str = ""
    latency_under_load: bool = False
    latency_source: str = ""
    pool_key: str = ""
    subset_names: tuple[str, ...] = ()
    metric_keys: tuple[MetricKey, ...] = ()

    @property
    def has_subset(self) -> bool:
        """Whether the run has the class-subset mAP@0.5 and small-object mAP@0.5."""
        return not (
            math.isnan(self.values[MAP50_SUBSET]) or math.isnan(self.values[MAP50_SMALL_SUBSET])
        )


def find_results(roots: Iterable[Path]) -> list[tuple[Path, Path]]:
    """Finds every ``results.json`` at or below the roots.

    Args:
        roots: Folders (searched recursively) or results files.

    Returns:
        ``(root, results_file)`` pairs sorted by file path; a file reachable from two roots
        is listed once, under the first root given.

    Raises:
        ReportError: If a root does not exist.
    """
    found: dict[Path, tuple[Path, Path]] = {}
    for root in roots:
        if not root.exists():
            raise ReportError(f"{root}: no such file or folder")
        paths = [root] if root.is_file() else sorted(root.rglob(RESULTS_FILE))
        for path in paths:
            found.setdefault(path.resolve(), (root, path))
    return sorted(found.values(), key=lambda pair: pair[1].as_posix())


def find_failed_jobs(roots: Iterable[Path]) -> list[dict[str, Any]]:
    """Reads the failed jobs recorded in every ``failed.json`` at or below the roots.

    A job appears in its sweep's file and in its own folder's: it is listed once (by job
    folder). A job whose folder holds a ``results.json`` (rerun since, and finished) is not
    listed. Unreadable files and entries are skipped; they never break the report.

    Args:
        roots: Folders (searched recursively) or files; missing roots are ignored here.

    Returns:
        The entries (``job``, ``overrides``, ``status``, ``error``, ``job_dir``), sorted by job
        folder and job number.
    """
    found: dict[str, dict[str, Any]] = {}
    for root in roots:
        if not root.is_dir():
            continue
        for path in sorted(root.rglob(FAILED_FILE)):
            try:
                entries = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            for entry in entries if isinstance(entries, list) else []:
                if not isinstance(entry, Mapping):
                    continue
                job_dir = str(entry.get("job_dir") or path.parent)
                if (Path(job_dir) / RESULTS_FILE).is_file():
                    continue
                found.setdefault(str(Path(job_dir).resolve()), {**entry, "job_dir": job_dir})
    return sorted(found.values(), key=lambda e: (e["job_dir"], str(e.get("job", ""))))


def run_name(root: Path, path: Path) -> str:
    """Names a run by its folder relative to ``root`` (the folder's own name at the root)."""
    folder = path.parent
    if root.is_file() or folder.resolve() == root.resolve():
        return folder.resolve().name
    return folder.relative_to(root).as_posix()


def _number(value: Any) -> float:
    """A JSON number as a float; NaN for anything else and for COCO's -1 (no objects)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    value = float(value)
    return math.nan if value < 0 else value


def _lookup(tree: Mapping[str, Any], *keys: str) -> Any:
    node: Any = tree
    for key in keys:
        if not isinstance(node, Mapping) or key not in node:
            return None
        node = node[key]
    return node


def _total_latency(results: Mapping[str, Any]) -> float:
    latency = results.get("latency")
    if isinstance(latency, Mapping):
        for key in TOTAL_LATENCY_KEYS:
            if isinstance(latency.get(key), int | float):
                return _number(latency[key])
    return _number(results.get("latency_ms"))


#: A re-timed inference latency beside ``results.json`` (e.g. from one round-robin run of every
#: variant, ``tools/cpu_study.py latency``); it replaces the figure measured after training.
LATENCY_FILE = "latency.json"


def _latency_record(path: Path, results: Mapping[str, Any]) -> tuple[Mapping[str, Any], bool]:
    """The latency the report uses: ``latency.json`` beside the results if any, else the run's.

    Returns:
        ``(record, retimed)``: the record, and whether it is the ``latency.json`` one.

    Raises:
        ReportError: If ``latency.json`` is unreadable or not a mapping.
    """
    retimed = path.parent / LATENCY_FILE
    if retimed.is_file():
        try:
            record = json.loads(retimed.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ReportError(f"{retimed}: not a readable latency file ({exc})") from None
        if not isinstance(record, Mapping):
            raise ReportError(f"{retimed}: not a readable latency file (not a mapping)")
        return record, True
    latency = results.get("latency")
    return (latency if isinstance(latency, Mapping) else {}), False


def load_results(path: Path) -> dict[str, Any]:
    """Reads a results file as a mapping with a ``metrics`` section.

    Raises:
        ReportError: If the file is unreadable, not JSON, or not a yoloz results file.
    """
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(results, dict) or not isinstance(results.get("metrics"), dict):
        raise ReportError(f"{path}: no 'metrics' section; not a yoloz results file")
    return results


def read_run(path: Path, root: Path | None = None) -> Run:
    """Reads one ``results.json`` into a :class:`Run` (variant and scale not yet named).

    Args:
        path: The results file.
        root: The root it was found under (names the run); defaults to its folder.

    Raises:
        ReportError: If the file is broken, has no model config, or lacks mAP@0.5 or
            small-object mAP@0.5.
    """
    results = load_results(path)
    config = results.get("config") if isinstance(results.get("config"), dict) else {}
    model = config.get("model") if isinstance(config.get("model"), dict) else None
    if model is None and isinstance(results.get("model_config"), dict):
        model = results["model_config"]
    if not model:
        raise ReportError(f"{path}: no model config; cannot name the variant")
    metrics = results["metrics"]
    missing = [key for key in REQUIRED_METRICS if math.isnan(_number(metrics.get(key)))]
    if missing:
        raise ReportError(f"{path}: metric {missing[0]!r} missing")
    values = {key: _number(metrics.get(key)) for key in METRIC_KEYS}
    published = tuple(
        key
        for key in metric_keys_from_plain(results.get(PUBLISHED_KEYS_ENTRY))
        if key.name not in VALUE_KEYS
    )
    img_size = results.get("img_size", config.get("img_size"))
    latency, retimed = _latency_record(path, results)
    values.update(
        {
            "img_size": _number(img_size),
            "epochs": _number(_lookup(config, "trainer", "max_epochs")),
            "seed": _number(config.get("seed")),
            LATENCY_INFERENCE: _number(latency.get("inference_ms")),
            LATENCY_TOTAL: _total_latency(results),
            "params": _number(results.get("params")),
            "gflops": _number(results.get("gflops")),
        }
    )
    lr0 = _number(_lookup(config, "hyp", "lr0"))
    origin = results.get("provenance") if isinstance(results.get("provenance"), dict) else {}
    subset = results.get("class_subset")
    if subset is None and not math.isnan(values[MAP50_SUBSET]):
        # written before results.json named it: the test's default, yellow and blue
        subset = default_class_subset([str(n) for n in results.get("class_names") or []])
    return Run(
        path=path,
        name=run_name(root if root is not None else path.parent, path),
        model=model,
        config=config,
        lr0=None if math.isnan(lr0) else lr0,
        values={
            **{key: values[key] for key in VALUE_KEYS},
            **{key.name: _number(metrics.get(key.name)) for key in published},
        },
        fingerprint=origin.get("fingerprint") or training_fingerprint(config) or "",
        commit=code_label(origin.get("code")),
        latency_under_load=latency.get("under_load") is True,
        latency_source=(
            "" if math.isnan(values[LATENCY_INFERENCE]) else "retimed" if retimed else "in-run"
        ),
        pool_key=pool_key(config, path.parent / ANCHORS_FILE),
        subset_names=tuple(str(n) for n in subset) if isinstance(subset, list) else (),
        metric_keys=published,
    )


#: The anchors a run trained with (written at fit start by `yoloz.callbacks.AutoAnchor`).
ANCHORS_FILE = "anchors.yaml"


def trained_anchors(path: Path) -> list | None:
    """The anchors of an ``anchors.yaml`` as nested lists of pixels; None when unusable.

    Read by `yoloz.checkpoint.read_anchors_yaml`, the reader training's own files are read with.
    """
    if not path.is_file():
        return None
    try:
        return read_anchors_yaml(path).tolist()
    except ConfigError:
        return None


def pool_key(config: Mapping[str, Any], anchors_file: Path) -> str:
    """The run's training fingerprint with the anchors it trained with (see `Run.pool_key`)."""
    if not config:
        return ""
    anchors = trained_anchors(anchors_file)
    if anchors is not None and isinstance(config.get("model"), Mapping):
        config = {**config, "model": {**config["model"], "anchors": anchors}}
    return training_fingerprint(config) or ""


def code_label(code: Any) -> str:
    """``<commit>`` (``+dirty``), else ``yoloz <version>``, else ""."""
    if not isinstance(code, Mapping):
        return ""
    if code.get("commit"):
        return str(code["commit"])[:12] + ("+dirty" if code.get("dirty") else "")
    return f"yoloz {code['yoloz']}" if code.get("yoloz") else ""
