"""Checkpoints and run files: safe loading, validation, plain values and ``anchors.yaml``.

Every checkpoint yoloz reads goes through `load_checkpoint_file`: a container check
(`check_checkpoint_container`), then ``torch.load(weights_only=True)`` (`safe_load`), which
refuses any pickled object other than tensors and plain containers, then the check that the
file is a yoloz training checkpoint (`validate_checkpoint`). Whatever yoloz writes into a
checkpoint or a run file first goes through `to_plain`, so it loads back that way.

``anchors.yaml`` has one layout, written by `write_anchors_yaml` (training runs and
``tools/autoanchor.py``) and read by `read_anchors_yaml`::

    anchors: [[[w, h], ...], ...]   # [L, A, 2] pixels, finest level first
    levels: [P3, P4, P5]            # when known
    strides: [8, 16, 32]            # when known
    mode: check                     # then the keys of the auto-anchor report, if any
    bpr_before: 0.96
    ...
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from yoloz.errors import CheckpointError, ConfigError

#: The first bytes of a zip archive, torch's checkpoint container.
ZIP_MAGIC = b"PK\x03\x04"
#: Name of the anchors file in a run folder.
ANCHORS_FILE = "anchors.yaml"
#: Keys of the anchors file's layout; report keys never replace them.
ANCHORS_KEYS = ("anchors", "levels", "strides")


# ------------------------------------------------------------------------------ plain values


def to_plain(value: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """Converts a value into plain Python containers, numbers and strings.

    Checkpoints must only hold what ``torch.load(weights_only=True)`` accepts, and run files
    (YAML, JSON) only what their writers accept, so everything stored goes through this first.

    Conversions: OmegaConf containers are resolved; mappings become dicts with string keys,
    lists and tuples become lists (recursively); numpy scalars become Python numbers and
    numpy arrays nested lists; a one-element tensor becomes a number, any other tensor nested
    lists; paths become strings. ``None``, booleans, numbers and strings stay as they are.

    Args:
        value: The value to convert.
        default: Applied to any other object (e.g. ``str`` for JSON); None leaves such objects
            unchanged.

    Returns:
        The plain value.
    """
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(value, DictConfig | ListConfig):
            value = OmegaConf.to_container(value, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, Mapping):
        return {str(k): to_plain(v, default) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v, default) for v in value]
    if isinstance(value, torch.Tensor):
        return value.item() if value.numel() == 1 else value.tolist()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    return value if default is None else default(value)


# ------------------------------------------------------------------------ loading checkpoints


def check_checkpoint_container(path: str | Path) -> Path:
    """Checks that ``path`` is a file in torch's zip container (every Lightning checkpoint is).

    Telling a random or truncated file apart up front gives a clearer message than the
    unpickler's complaint about it.

    Returns:
        ``path`` as a `Path`.

    Raises:
        CheckpointError: If the file is missing, is a folder, cannot be read, or is not a zip
            archive.
    """
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a folder, not a checkpoint file")
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        with path.open("rb") as handle:
            magic = handle.read(len(ZIP_MAGIC))
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if magic != ZIP_MAGIC or not zipfile.is_zipfile(path):
        raise CheckpointError(
            f"{path}: not a readable checkpoint (not a PyTorch zip archive; empty, truncated "
            "or another kind of file)"
        )
    return path


def safe_load(path: str | Path, map_location: str | torch.device = "cpu") -> Any:
    """Loads a torch file with ``weights_only=True``: tensors and plain containers only.

    Args:
        path: The file.
        map_location: Where tensors are loaded.

    Returns:
        Whatever the file holds.

    Raises:
        CheckpointError: If the file is missing or no torch zip archive
            (`check_checkpoint_container`), carries other objects (a pickle that could run
            code), or cannot be read.
    """
    path = check_checkpoint_container(path)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(
            f"{path}: refused to load, the file holds objects other than tensors and plain "
            f"containers ({_unsafe_reason(exc)})"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from None


def validate_checkpoint(ckpt: Any, path: str | Path) -> dict:
    """Checks that a loaded object is a yoloz training checkpoint.

    Args:
        ckpt: What `safe_load` returned.
        path: The file it came from (for the message).

    Returns:
        ``ckpt``.

    Raises:
        CheckpointError: If it has no ``state_dict``, or no ``hyper_parameters`` with the
            ``model`` config and ``num_classes`` a `yoloz.module.YoloZModule` is built from.
    """
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{path}: not a Lightning checkpoint (no state_dict)")
    hparams = ckpt.get("hyper_parameters")
    if not isinstance(hparams, dict) or "model" not in hparams or "num_classes" not in hparams:
        raise CheckpointError(f"{path}: not a yoloz training checkpoint (no model config)")
    return ckpt


def load_checkpoint_file(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Loads a yoloz training checkpoint with ``weights_only=True`` semantics.

    Args:
        path: The ``.ckpt`` file.
        map_location: Where tensors are loaded.

    Returns:
        The checkpoint dictionary.

    Raises:
        CheckpointError: If the file is missing, unreadable, carries objects other than plain
            containers and tensors (a pickle that could run code), or is no yoloz checkpoint.
    """
    return validate_checkpoint(safe_load(path, map_location=map_location), path)


def _unsafe_reason(exc: BaseException) -> str:
    """The line of torch's weights-only error that names the refused object."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    for line in lines:
        if "Unsupported" in line or "global" in line.lower():
            return line.split(" Please ")[0][:200]
    return lines[0][:200] if lines else type(exc).__name__


# ------------------------------------------------------------------------------ anchors.yaml


def anchors_document(
    anchors: np.ndarray | torch.Tensor | Sequence,
    levels: Sequence[int | str] | None = None,
    strides: Sequence[int] | None = None,
    report: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The content of ``anchors.yaml`` (see the module docstring for the layout).

    Args:
        anchors: ``[L, A, 2]`` anchors in pixels.
        levels: Detection levels (``3`` or ``"P3"``), finest first.
        strides: Stride of each level in pixels.
        report: Report of `yoloz.autoanchor.check_and_fit_anchors` and any other plain keys;
            written after the anchors, never replacing ``anchors``/``levels``/``strides``.

    Returns:
        A plain dict.

    Raises:
        ValueError: If the anchors are not ``[L, A, 2]``.
    """
    if isinstance(anchors, torch.Tensor):
        anchors = anchors.detach().cpu().double().numpy()
    array = np.asarray(anchors, dtype=np.float64)
    if array.ndim != 3 or array.shape[-1] != 2:
        raise ValueError(f"anchors must be [levels, anchors, 2], got {array.shape}")
    doc: dict[str, Any] = {
        "anchors": [[[float(v) for v in pair] for pair in level] for level in array]
    }
    if levels is not None:
        doc["levels"] = [f"P{lvl}" if not str(lvl).startswith("P") else str(lvl) for lvl in levels]
    if strides is not None:
        doc["strides"] = [int(s) for s in strides]
    for key, value in to_plain(dict(report or {})).items():
        if key not in ANCHORS_KEYS:
            doc[key] = value
    return doc


def write_anchors_yaml(
    path: str | Path,
    anchors: np.ndarray | torch.Tensor | Sequence,
    levels: Sequence[int | str] | None = None,
    strides: Sequence[int] | None = None,
    report: Mapping[str, Any] | None = None,
) -> Path:
    """Writes ``anchors.yaml`` (`anchors_document`), creating the folder.

    Args:
        path: Output file.
        anchors: ``[L, A, 2]`` anchors in pixels.
        levels: Detection levels, finest first.
        strides: Stride of each level in pixels.
        report: Auto-anchor report and other plain keys.

    Returns:
        The path written.
    """
    path = Path(path)
    content = anchors_document(anchors, levels=levels, strides=strides, report=report)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(content, sort_keys=False, default_flow_style=None))
    return path


def read_anchors_yaml(path: str | Path) -> np.ndarray:
    """Reads the anchors of an ``anchors.yaml``: ``[L, A, 2]`` pixels (float64).

    Raises:
        ConfigError: If the file cannot be read or holds no ``[L, A, 2]`` anchors.
    """
    path = Path(path)
    try:
        content = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ConfigError(f"{path}: cannot read anchors ({error})") from error
    if not isinstance(content, dict) or "anchors" not in content:
        raise ConfigError(f"{path}: no 'anchors' key")
    try:
        anchors = np.asarray(content["anchors"], dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ConfigError(f"{path}: anchors must be [levels][anchors][2] numbers") from error
    if anchors.ndim != 3 or anchors.shape[-1] != 2:
        raise ConfigError(f"{path}: anchors must be [levels][anchors][2], got {anchors.shape}")
    return anchors
