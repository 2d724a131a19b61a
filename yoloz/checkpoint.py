"""Checkpoints and run files: safe loading, validation, plain values and ``anchors.yaml``.

Every checkpoint yoloz reads goes through `load_checkpoint_file`: a container check
(`check_checkpoint_container`), then ``torch.load(weights_only=True)`` (`safe_load`), which
refuses any pickled object other than tensors and plain containers, then the check that the
file is a yoloz training checkpoint (`validate_checkpoint`). Whatever yoloz writes into a
checkpoint or a run file first goes through `yoloz.plain.to_plain`, so it loads back that way.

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
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from yoloz.errors import CheckpointError, ConfigError
from yoloz.plain import to_plain

#: The first bytes of a zip archive, torch's checkpoint container.
ZIP_MAGIC = b"PK\x03\x04"
#: Name of the anchors file in a run folder.
ANCHORS_FILE = "anchors.yaml"
#: Keys of the anchors file's layout; report keys never replace them.
ANCHORS_KEYS = ("anchors", "levels", "strides")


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


# ------------------------------------------------------------------- foreign pickles, inert


class InertObject:
    """Stand-in for a class of a foreign pickle: keeps its state and never runs its code.

    `InertUnpickler` creates one subclass per pickled class (named like it, with
    ``__module__`` set to the original module), so ``type(obj).__qualname__`` still tells what
    the object was. Unpickling calls no constructor of the original class: the object gets
    its state through `__setstate__` (``state`` holds the attributes, e.g. ``_modules`` and
    ``_parameters`` of an ``nn.Module``) and any constructor arguments land in ``args``.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args = args
        self.kwargs = kwargs
        self.state: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        """Stores the pickled state (a dict, or a ``(dict, slots)`` pair) without using it."""
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[0], dict | None):
            merged = dict(state[0] or {})
            merged.update(state[1] or {})
            state = merged
        self.__dict__.setdefault("args", ())
        self.__dict__.setdefault("kwargs", {})
        self.state = state if isinstance(state, dict) else {"value": state}

    def __repr__(self) -> str:
        return f"<inert {type(self).__module__}.{type(self).__qualname__}>"


#: Globals a torch checkpoint needs to rebuild tensors, allowed by `InertUnpickler`.
TORCH_REBUILD_GLOBALS = frozenset(
    {
        ("torch._utils", "_rebuild_tensor"),
        ("torch._utils", "_rebuild_tensor_v2"),
        ("torch._utils", "_rebuild_parameter"),
        ("torch._utils", "_rebuild_parameter_with_state"),
        ("collections", "OrderedDict"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("__builtin__", "set"),
        ("torch", "Size"),
        ("_codecs", "encode"),  # bytes under pickle protocol 2 (str -> bytes, nothing else)
    }
)


class InertUnpickler(pickle.Unpickler):
    """A pickle reader that maps the classes of named modules to `InertObject` stand-ins.

    It resolves only: torch's tensor rebuild functions, ``collections.OrderedDict``, ``set``,
    ``torch.Size``, ``_codecs.encode``, torch dtypes (`TORCH_REBUILD_GLOBALS`); and, as inert
    stand-ins, the classes of ``torch.nn`` and of the modules whose dotted name starts with
    one of ``inert_prefixes``. Any other global (``os.system``, ``builtins.eval``, ...) raises
    ``pickle.UnpicklingError`` before anything runs. Used through ``torch.load(...,
    pickle_module=...)`` (`inert_load`), which supplies the storages.

    Set `inert_prefixes` on a subclass (see `inert_load`).
    """

    inert_prefixes: tuple[str, ...] = ()
    _stand_ins: dict[tuple[str, str], type] = {}

    def find_class(self, module: str, name: str) -> Any:
        """Resolves an allowed global or an inert stand-in; refuses everything else."""
        if (module, name) in TORCH_REBUILD_GLOBALS:
            return _resolve(module, name)
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        if _has_prefix(module, ("torch.nn.modules", "torch.nn", *self.inert_prefixes)):
            if not name.isidentifier():
                raise pickle.UnpicklingError(f"refused global {module}.{name}")
            key = (module, name)
            if key not in InertUnpickler._stand_ins:
                stand_in = type(name, (InertObject,), {"__module__": module})
                InertUnpickler._stand_ins[key] = stand_in
            return InertUnpickler._stand_ins[key]
        raise pickle.UnpicklingError(f"refused global {module}.{name}")


def _has_prefix(module: str, prefixes: Sequence[str]) -> bool:
    return any(module == prefix or module.startswith(prefix + ".") for prefix in prefixes)


def _resolve(module: str, name: str) -> Any:
    import builtins
    import collections

    if module in ("builtins", "__builtin__"):
        return getattr(builtins, name)
    if module == "collections":
        return getattr(collections, name)
    if module == "_codecs":
        import codecs

        return codecs.encode
    if module == "torch":
        return getattr(torch, name)
    return getattr(torch._utils, name)


def inert_load(
    path: str | Path, inert_prefixes: Sequence[str], map_location: str | torch.device = "cpu"
) -> Any:
    """Reads a torch file that pickles foreign classes, without importing or running them.

    Args:
        path: The file (torch's zip container).
        inert_prefixes: Module prefixes whose classes become `InertObject` stand-ins (e.g.
            ``("models", "utils")`` for a YOLOv5 checkpoint); ``torch.nn`` always does.
        map_location: Where tensors are loaded.

    Returns:
        What the file holds, with stand-ins in place of the foreign objects.

    Raises:
        CheckpointError: If the file is not a torch zip archive, refers to any other global
            (a pickle that could run code), or cannot be read.
    """
    import types

    path = check_checkpoint_container(path)
    unpickler = type("BoundInertUnpickler", (InertUnpickler,), {})
    unpickler.inert_prefixes = tuple(inert_prefixes)
    module = types.ModuleType("yoloz_inert_pickle")
    module.Unpickler = unpickler  # type: ignore[attr-defined]
    module.load = _refuse_legacy  # type: ignore[attr-defined]
    module.__dict__["UnpicklingError"] = pickle.UnpicklingError
    try:
        return torch.load(path, map_location=map_location, weights_only=False, pickle_module=module)
    except pickle.UnpicklingError as exc:
        raise CheckpointError(f"{path}: refused to load ({exc})") from None
    except (RuntimeError, EOFError, OSError, ValueError, AttributeError, TypeError) as exc:
        raise CheckpointError(f"{path}: not a readable checkpoint ({exc})") from None


def _refuse_legacy(*args: Any, **kwargs: Any) -> Any:
    raise pickle.UnpicklingError("legacy (non-zip) torch files are not read")
