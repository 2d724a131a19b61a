"""Where a result came from: the code, the libraries and a fingerprint of what was trained.

Every ``results.json`` carries `provenance`: the yoloz version with the git commit of the
checkout it runs from (and whether that checkout had uncommitted changes), the versions of
Python, torch, torchvision, Lightning and NumPy, and `training_fingerprint` of the run's
composed config. Two runs with the same fingerprint and seed trained the same model on the same
data with the same recipe; with deterministic training (the CPU default) and the same speed
settings (``module.channels_last``, ``compile``, ``optimizer_impl``, which change float rounding
only and are left out of the fingerprint) they are the same run.
"""

from __future__ import annotations

import functools
import hashlib
import json
import platform
import subprocess
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

#: Top-level keys of the training config that change what is learnt, and for the nodes among
#: them the keys that do not (run bookkeeping, speed-only loader and training-step settings).
FINGERPRINT_KEYS = ("model", "hyp", "data", "module", "trainer")
FINGERPRINT_SCALARS = ("img_size", "batch_size", "nominal_batch_size", "init_from")
IGNORED = {
    # The model's ``name`` is a label: the architecture is in the other model keys.
    "model": {"name"},
    # ``cache_images`` gives the same samples (tests/data/test_speed.py), only sooner.
    "data": {
        "num_workers",
        "pin_memory",
        "persistent_workers",
        "progress",
        "scan_cache",
        "seed",
        "cache_images",
    },
    "module": {"channels_last", "compile", "optimizer_impl"},
    "trainer": {
        "_target_",
        "enable_progress_bar",
        "enable_model_summary",
        "log_every_n_steps",
        "fast_dev_run",
        "limit_test_batches",
        "benchmark",
        "profiler",
    },
}
#: Options that are off by default, left out of the fingerprint while they hold an off value:
#: a run with the option off trains as one from before the option existed, and has its
#: fingerprint (``module.freeze``: null, 0 or [] freezes nothing; ``data.single_cls``: false).
OFF_VALUES: dict[str, dict[str, tuple[Any, ...]]] = {
    "module": {"freeze": (None, 0, [])},
    "data": {"single_cls": (False,)},
}
#: Keys that hold file locations: a dataset's path names the data; everything else is a place.
PATH_KEYS = {"paths", "output_dir", "runs_dir", "default_root_dir", "predict_source"}
LIBRARIES = ("torch", "torchvision", "lightning", "numpy")


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items() if str(k) not in PATH_KEYS}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _left_out(node: str, key: str, value: Any) -> bool:
    """Whether ``node.key`` stays out of the fingerprint (`IGNORED`, or `OFF_VALUES` when off)."""
    if key in IGNORED.get(node, set()):
        return True
    return value in OFF_VALUES.get(node, {}).get(key, ())


def fingerprint_values(config: Mapping[str, Any]) -> dict[str, Any]:
    """The plain values of a composed training config that change training.

    The model (without its name), hyp, data (without loader speed settings and the image
    cache), module and trainer (without display and logging settings) nodes, and the image
    size, batch sizes and initial weights. Left out: the seed (recorded beside the
    fingerprint), tags, paths, loggers, callbacks, the test after fit and its latency
    settings, worker counts, the training step's speed settings, and options at their off
    value (`OFF_VALUES`).

    Args:
        config: A resolved ``train`` config as plain containers.

    Returns:
        ``{key: value}`` in a fixed order.
    """
    values: dict[str, Any] = {}
    for key in FINGERPRINT_KEYS:
        node = config.get(key)
        if isinstance(node, Mapping):
            node = {k: v for k, v in node.items() if not _left_out(key, k, v)}
        values[key] = _plain(node)
    for key in FINGERPRINT_SCALARS:
        values[key] = _plain(config.get(key))
    return values


def training_fingerprint(config: Mapping[str, Any] | None) -> str | None:
    """A 16-hex-digit SHA-256 of `fingerprint_values` (None without a training config)."""
    if not config or "model" not in config or "hyp" not in config:
        return None
    canonical = json.dumps(fingerprint_values(config), sort_keys=True, default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def _git(*args: str) -> str | None:
    root = Path(__file__).resolve().parent
    try:
        done = subprocess.run(
            ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


@functools.cache
def code_version() -> dict[str, Any]:
    """``{"yoloz": version, "commit": sha or None, "dirty": bool or None}``.

    The commit is that of the git checkout the package runs from (None for an installed wheel);
    ``dirty`` says whether tracked files differ from it.
    """
    try:
        version = metadata.version("yoloz")
    except metadata.PackageNotFoundError:
        version = None
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"yoloz": version, "commit": commit, "dirty": None if commit is None else bool(status)}


@functools.cache
def library_versions() -> dict[str, str | None]:
    """Python and `LIBRARIES` versions (None for a library that is not installed)."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def provenance(training_config: Mapping[str, Any] | None, seed: int | None = None) -> dict:
    """The ``provenance`` entry of ``results.json``.

    Args:
        training_config: The resolved training config of the run (None: unknown, e.g. a
            checkpoint without its run folder).
        seed: The run's seed (from the config when None).

    Returns:
        ``{"code": code_version(), "libraries": library_versions(), "fingerprint", "seed"}``.
    """
    if seed is None and training_config:
        seed = training_config.get("seed")
    return {
        "code": dict(code_version()),
        "libraries": dict(library_versions()),
        "fingerprint": training_fingerprint(training_config),
        "seed": seed,
    }
