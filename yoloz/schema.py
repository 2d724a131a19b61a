"""Typed schemas of the ``hyp`` and ``module`` config nodes, with their one set of defaults.

Single source of values: the packaged YAML. ``conf/hyp/scratch_low.yaml`` holds a value for
every ``hyp`` key and ``conf/train.yaml``'s ``module`` node one for every `YoloZModule` keyword
of that node. The dataclasses below declare the names and types only: none of their fields has
a default, so no value is written twice. Every reader of a default asks this module:

- Hydra: `yoloz.config` registers `hyp_schema` and `module_schema` (these dataclasses filled
  with the YAML values) as ``schema/hyp`` and ``schema/module``, first in ``conf/train.yaml``'s
  defaults list. The nodes are then typed and closed: every key exists (``hyp=scratch_v5``
  keeps scratch_low's ``balance``), a value of the wrong type and a key the schema lacks are
  errors, and `check_key` turns a misspelled override into one line naming the close match.
- Python: `complete_hyp` (and `complete` for ``module`` and ``module.eval_cfg``) fills a
  partial mapping from the same values and rejects unknown keys. A hyp is completed once, at
  the two doors it enters by: `YoloZModule` and `YoloDataModule`. What they hand it to (the
  dataset, the box filter, the loss, the optimiser helpers) takes the complete hyp and reads
  ``hyp["key"]``; a caller of those alone completes its hyp first.

Adding a key: a field here and its value in the YAML (``tests/test_schema.py`` checks both).

This module reads the YAML itself (`read_config`) and imports nothing of `yoloz.config`: the
config module builds on the schema (typed nodes, key checks), never the reverse.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from typing import Any

import yaml

from yoloz.errors import ConfigError, unknown_key_error
from yoloz.plain import to_plain

#: The package holding the config tree ``conf/`` (installed as ``yoloz.conf``; pyproject.toml).
CONFIG_MODULE = "yoloz.conf"


def read_config(name: str) -> dict[str, Any]:
    """One config file of the tree as a plain dict (safe YAML; e.g. ``"train"``, ``"hyp/x"``).

    The file is read as it is installed, without Hydra: the schema's defaults come from here,
    and `yoloz.config` (which composes with Hydra) reads option files through it too.
    """
    *folders, stem = name.split("/")
    text = resources.files(CONFIG_MODULE).joinpath(*folders, f"{stem}.yaml").read_text()
    return yaml.safe_load(text) or {}


#: Where the values of each schema node live: (config file under conf/, key in it or None).
SOURCES: dict[str, tuple[str, str | None]] = {
    "hyp": ("hyp/scratch_low", None),
    "module": ("train", "module"),
}


@dataclass
class HypSchema:
    """Training hyperparameters (``hyp``): optimiser, schedule, loss and augmentation.

    Meanings and values: ``conf/hyp/scratch_low.yaml``.
    """

    # Optimiser and schedule (yoloz.optim)
    optimizer: str
    lr0: float
    lrf: float
    lr_schedule: str
    momentum: float
    nesterov: bool
    weight_decay: float
    warmup_epochs: float
    warmup_momentum: float
    warmup_bias_lr: float
    # Loss (yoloz.loss)
    box: float
    cls: float
    obj: float
    anchor_t: float
    label_smoothing: float
    balance: list[float] | None
    # Augmentation (yoloz.data)
    hsv_h: float
    hsv_s: float
    hsv_v: float
    degrees: float
    translate: float
    scale: float
    shear: float
    perspective: float
    flipud: float
    fliplr: float
    mosaic: float
    mixup: float
    close_mosaic: int
    min_box_side: float
    min_box_area_ratio: float
    max_box_aspect: float


@dataclass
class EvalSchema:
    """Validation/test NMS of `YoloZModule` (``module.eval_cfg``)."""

    conf_thres: float
    iou_thres: float
    max_det: int
    multi_label: bool


@dataclass
class ModuleSchema:
    """`YoloZModule` keywords besides model, data, hyp and sizes (``module``).

    Meanings: `yoloz.module.YoloZModule`; values: ``conf/train.yaml``.
    """

    clip_grad_norm: float | None
    ema_decay: float
    ema_tau: float
    warmup_min_iters: int
    lr_lag: bool
    max_nonfinite_steps: int
    autoanchor: Any  # true, false, "check", "force" or "off" (OmegaConf has no bool | str)
    anchor_generations: int
    anchor_init: str
    freeze: Any  # null, a number of backbone units, "backbone", "backbone+neck" or prefixes
    channels_last: Any  # true, false or "auto"
    compile: Any  # true, false or "auto"
    optimizer_impl: str
    eval_cfg: EvalSchema


#: The schema of each node, by its dotted path in the training config.
SCHEMAS: dict[str, type] = {"hyp": HypSchema, "module": ModuleSchema}


@functools.cache
def _field_types(schema: type) -> dict[str, type | None]:
    """Field name -> nested schema (a dataclass) or None for a leaf, in declaration order."""
    hints = typing.get_type_hints(schema)
    return {
        f.name: hints[f.name] if dataclasses.is_dataclass(hints[f.name]) else None
        for f in dataclasses.fields(schema)
    }


def _schema_at(path: str) -> type:
    """The schema of a dotted node path (``"hyp"``, ``"module"``, ``"module.eval_cfg"``)."""
    root, *rest = path.split(".")
    schema = SCHEMAS[root]
    for part in rest:
        nested = _field_types(schema)[part]
        if nested is None:
            raise KeyError(path)
        schema = nested
    return schema


def keys(path: str) -> list[str]:
    """The keys of a schema node (``keys("hyp")``, ``keys("module.eval_cfg")``)."""
    return list(_field_types(_schema_at(path)))


def check_key(dotted: str) -> None:
    """Raises a one-line `ConfigError` when a dotted key is not in its node's schema.

    Keys outside the schema nodes, and keys below a leaf (``hyp.balance.0``), pass.

    Args:
        dotted: A config key as in an override, e.g. ``"hyp.mosiac"``.

    Raises:
        ConfigError: ``unknown key hyp.mosiac; did you mean hyp.mosaic?``.
    """
    root, *parts = dotted.split(".")
    if root not in SCHEMAS:
        return
    path, schema = root, SCHEMAS[root]
    for part in parts:
        fields = _field_types(schema)
        if part not in fields:
            raise unknown_key_error(path, part, list(fields))
        nested = fields[part]
        if nested is None:
            return
        path, schema = f"{path}.{part}", nested


def check_value(dotted: str, value: Any, shown: str | None = None) -> None:
    """Raises a one-line `ConfigError` when ``value`` does not fit the type of a schema key.

    Args:
        dotted: A key of a schema node (`check_key` passed), e.g. ``"hyp.lr0"``.
        value: The value as Hydra's override grammar parses it.
        shown: How to name the setting in the message (default ``"<dotted>=<value>"``).

    Raises:
        ConfigError: ``hyp.lr0=abc: Value 'abc' of type 'str' could not be converted to Float``.
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    root, _, rest = dotted.partition(".")
    if root not in SCHEMAS or not rest:
        return
    node = OmegaConf.structured(_instance(root))
    try:
        OmegaConf.update(node, rest, value, merge=True)
    except OmegaConfBaseException as exc:
        reason = str(exc).strip().splitlines()[0]
        raise ConfigError(f"{shown or f'{dotted}={value}'}: {reason}") from None


@functools.cache
def _defaults(path: str) -> dict[str, Any]:
    """The packaged values of a node, checked against its schema (cached; do not mutate)."""
    root, *rest = path.split(".")
    name, key = SOURCES[root]
    values = read_config(name)
    for part in [key, *rest] if key is not None else rest:
        values = values[part]
    expected = keys(path)
    missing = [k for k in expected if k not in values]
    if missing:
        raise ConfigError(f"conf/{name}.yaml lacks the {path} keys {missing} (yoloz.schema)")
    for key in values:
        if key not in expected:
            raise unknown_key_error(path, key, expected)
    fields = _field_types(_schema_at(path))
    return {k: _defaults(f"{path}.{k}") if fields[k] else values[k] for k in expected}


def defaults(path: str) -> dict[str, Any]:
    """A fresh copy of the default values of a node (``"hyp"``, ``"module"``, ...)."""
    return copy.deepcopy(_defaults(path))


def hyp_defaults() -> dict[str, Any]:
    """Every ``hyp`` key with its value from ``conf/hyp/scratch_low.yaml``."""
    return defaults("hyp")


def module_defaults() -> dict[str, Any]:
    """Every ``module`` key with its value from ``conf/train.yaml`` (``eval_cfg`` included)."""
    return defaults("module")


def complete(path: str, mapping: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A node's mapping with every missing key filled from the defaults.

    Nested nodes are completed too (``module.eval_cfg``). Values are taken as given (types are
    enforced when Hydra composes the config; consumers convert with ``float()``/``int()``).

    Args:
        path: ``"hyp"``, ``"module"`` or ``"module.eval_cfg"``.
        mapping: A partial (or complete) node: dict, DictConfig or None for the defaults (a
            nested node given as None is its defaults too).

    Returns:
        A plain dict with exactly the schema's keys, in schema order.

    Raises:
        ConfigError: For a key the schema lacks, naming the close matches.
    """
    given = to_plain(mapping) if mapping is not None else {}
    fields = _field_types(_schema_at(path))
    for key in given:
        if key not in fields:
            raise unknown_key_error(path, str(key), list(fields))
    out = defaults(path)
    for key, value in given.items():
        nested = fields[key]
        out[key] = complete(f"{path}.{key}", value) if nested else value
    return out


def complete_hyp(mapping: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """`complete` for ``hyp``: a partial hyp mapping with scratch_low's values filled in."""
    return complete("hyp", mapping)


def _instance(path: str) -> Any:
    schema = _schema_at(path)
    values = _defaults(path)
    args = {
        key: _instance(f"{path}.{key}") if nested else copy.deepcopy(values[key])
        for key, nested in _field_types(schema).items()
    }
    return schema(**args)


def hyp_schema() -> HypSchema:
    """`HypSchema` holding the default values: the node Hydra composes ``hyp`` onto."""
    return _instance("hyp")


def module_schema() -> ModuleSchema:
    """`ModuleSchema` holding the default values: the node Hydra composes ``module`` onto."""
    return _instance("module")
