"""``metadata.yaml``: what a runtime needs to know about an exported model.

Every export folder holds the model file(s) and this file::

    format: onnx                 # a row of yoloz.export.formats.FORMATS
    model_file: model.onnx       # relative to the folder
    model: yoloz_s               # preset name
    class_names: [yellow, blue, orange, large_orange]
    num_classes: 4
    strides: [8, 16, 32]         # detection strides, finest first
    size_divisibility: 32        # input height and width must be multiples of this
    anchors: [[[w, h], ...], ...]
    img_size: 640                # the long side the model was exported (and trained) for
    input_shape: [1, 3, 640, 640]  # null entries are dynamic
    dynamic: false
    precision: fp32              # fp32 | fp16 | int8
    nms: false                   # true: output [B, max_det, 6] after NMS
    output: decoded [B, N, 5 + nc] (cx, cy, w, h px, objectness, class probabilities)
    letterbox: {fill: 114, pad: bottom-right to input_shape, multiple: 32}
    thresholds: {detect: {...}, eval: {...}}
    source: {checkpoint: path, sha256: ..., preset: null}
    params: 7012345
    gflops: 15.9
    versions: {yoloz: 0.1.0, torch: 2.14.1, onnx: ...}
    plugin: mylab.fmt            # only for a plugin's format: the module that registers it

It is read with ``yaml.safe_load`` only, and its ``format`` must name a registered row: a
plugin's format is known once its module is imported (``plugins: [mylab.fmt]`` or an entry
point); reading the file never imports what it names.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from yoloz.checkpoint import to_plain
from yoloz.errors import ConfigError
from yoloz.export.formats import BACKENDS, FORMATS, all_backends

#: The metadata file of an export folder.
METADATA_FILE = "metadata.yaml"
#: Keys every metadata file has.
REQUIRED_KEYS = (
    "format",
    "model_file",
    "class_names",
    "strides",
    "size_divisibility",
    "img_size",
    "input_shape",
    "precision",
    "nms",
)


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(chunk), b""):
            digest.update(block)
    return digest.hexdigest()


def write_metadata(folder: str | os.PathLike, metadata: Mapping[str, Any]) -> Path:
    """Writes ``metadata.yaml`` into an export folder and returns its path."""
    path = Path(folder) / METADATA_FILE
    path.write_text(yaml.safe_dump(to_plain(dict(metadata), default=str), sort_keys=False))
    return path


def find_metadata(model_file: str | os.PathLike) -> tuple[Path, Path]:
    """The export folder's metadata file and model file for a model path or folder.

    Args:
        model_file: An export folder, its ``metadata.yaml``, or a model file inside it.

    Returns:
        ``(metadata path, model path)``.

    Raises:
        ConfigError: If the path does not exist or has no ``metadata.yaml`` beside it.
    """
    path = Path(model_file).expanduser()
    if not path.exists():
        raise ConfigError(f"{path}: no such model file or export folder")
    folder = path if path.is_dir() else path.parent
    meta_path = folder / METADATA_FILE
    if not meta_path.is_file():
        raise ConfigError(
            f"{path}: no {METADATA_FILE} beside it; runtime models come from yoloz-export, "
            "which writes one"
        )
    return meta_path, path


def read_metadata(model_file: str | os.PathLike) -> tuple[dict[str, Any], Path]:
    """Reads and checks the metadata of an export and locates its model file.

    Args:
        model_file: An export folder, its ``metadata.yaml``, or the model file in it.

    Returns:
        ``(metadata, model file)``.

    Raises:
        ConfigError: If the metadata is unreadable, incomplete or names a missing file.
    """
    meta_path, given = find_metadata(model_file)
    try:
        metadata = yaml.safe_load(meta_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"{meta_path}: unreadable ({exc})") from None
    if not isinstance(metadata, dict):
        raise ConfigError(f"{meta_path}: not a mapping of export metadata")
    missing = [key for key in REQUIRED_KEYS if key not in metadata]
    if missing:
        raise ConfigError(f"{meta_path}: missing {', '.join(missing)} (not a yoloz export?)")
    if metadata["format"] not in FORMATS:
        raise ConfigError(_unknown_format(meta_path, metadata))
    model_path = meta_path.parent / str(metadata["model_file"])
    named = given.is_dir() or given.name == METADATA_FILE
    same = (
        given.resolve() == model_path.resolve()
        or given.resolve() == model_path.with_suffix(".bin").resolve()
    )
    if not named and not same:
        raise ConfigError(
            f"{given}: {meta_path} describes {metadata['model_file']} "
            f"({metadata['format']}), not this file"
        )
    if not model_path.is_file():
        raise ConfigError(f"{model_path}: missing (named by {meta_path})")
    return metadata, model_path


def _unknown_format(meta_path: Path, metadata: Mapping[str, Any]) -> str:
    """The error for a format no row describes; it names the plugin the export records."""
    message = f"{meta_path}: unknown format {metadata['format']!r}; one of {', '.join(FORMATS)}"
    plugin = metadata.get("plugin")
    if plugin:
        message += (
            f" (format {metadata['format']!r} is registered by the plugin {plugin}: import it "
            f"with plugins=[{plugin}], or install its package)"
        )
    return message


def choose_backend(metadata: Mapping[str, Any], backend: str | None, where: Path) -> str:
    """The backend to run an export with: the one asked for, if it runs that format.

    Raises:
        ConfigError: For an unknown backend or one that cannot run the export's format.
    """
    fmt = str(metadata["format"])
    if backend in (None, "", "auto"):
        backend = FORMATS[fmt].backend
        if backend not in BACKENDS:
            raise ConfigError(
                f"{where} is a {fmt} model, run by backend {backend!r}, which is not registered"
            )
        return backend
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r}; one of {', '.join(all_backends())}")
    runs = BACKENDS[backend].formats
    if fmt not in runs:
        raise ConfigError(
            f"{where} is a {fmt} model; backend={backend} runs "
            f"{' or '.join(runs)} (use backend={FORMATS[fmt].backend})"
        )
    return backend
