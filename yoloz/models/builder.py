"""Building detectors: from a plain model config, or from a preset in ``conf/model/``.

A model config is the Hydra ``model`` node::

    {name, depth_multiple, width_multiple, levels, unused_levels, anchors_per_level, anchors,
     backbone: {name, ...options}, neck: {name, ...options}, head: {name, ...options}}

Component ``name`` keys are resolved through the registries. The builder passes each
component what it derives from the rest of the config, so channels are never retyped:

* backbone: ``depth_multiple``, ``width_multiple``, ``out_levels`` (``min(levels)`` .. 5, or
  .. ``max(levels)`` with ``unused_levels: drop``);
* neck: ``in_channels`` (the backbone's ``out_channels``), ``levels``, ``depth_multiple``;
* head: ``in_channels`` (the neck's ``out_channels``), ``levels``, ``num_classes``,
  ``anchors`` (``[L, A, 2]`` pixels).

Any other key of a component node is passed to its constructor as an option.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import inspect
from collections.abc import Mapping
from typing import Any

from yoloz.config import compose, config_options, group_options, read_option
from yoloz.errors import ConfigError
from yoloz.models.anchors import check_anchors_per_level, resolve_anchors
from yoloz.models.detector import Detector, size_divisibility_of
from yoloz.models.levels import check_levels, check_unused_levels, input_levels
from yoloz.plain import to_plain
from yoloz.plugins import PluginError, import_plugin, is_builtin
from yoloz.registry import BACKBONES, HEADS, NECKS, Registry

MODEL_GROUP = "model"
COMPONENTS: dict[str, Registry] = {"backbone": BACKBONES, "neck": NECKS, "head": HEADS}
CONFIG_DEFAULTS: dict[str, Any] = {
    "depth_multiple": 1.0,
    "width_multiple": 1.0,
    "levels": [3, 4, 5],
    "unused_levels": "keep",
    "anchors_per_level": 3,
    "anchors": "default",
}
CONFIG_KEYS = ("name", *CONFIG_DEFAULTS, *COMPONENTS)
OVERRIDE_KEYS = (*COMPONENTS, *CONFIG_DEFAULTS)


def build_model_from_config(cfg: Mapping[str, Any], num_classes: int) -> Detector:
    """Builds a detector from a model config (a dict or the Hydra ``model`` node).

    Args:
        cfg: The model config (see the module docstring).
        num_classes: Number of classes.

    Raises:
        ConfigError: For missing, unknown or inconsistent values; messages name valid choices.
        RegistryError: For an unknown component name (with the registered names).
    """
    config = normalize_config(cfg)
    if isinstance(num_classes, bool) or not isinstance(num_classes, int) or num_classes < 1:
        raise ConfigError(f"num_classes must be an integer >= 1, got {num_classes!r}")
    levels = config["levels"]
    depth, width = float(config["depth_multiple"]), float(config["width_multiple"])
    anchors = resolve_anchors(config["anchors"], levels, config["anchors_per_level"])
    backbone = build_component(
        "backbone",
        config["backbone"],
        depth_multiple=depth,
        width_multiple=width,
        out_levels=input_levels(levels, config["unused_levels"]),
    )
    neck = build_component(
        "neck",
        config["neck"],
        in_channels=dict(backbone.out_channels),
        levels=list(levels),
        depth_multiple=depth,
    )
    head = build_component(
        "head",
        config["head"],
        in_channels=dict(neck.out_channels),
        levels=list(levels),
        num_classes=num_classes,
        anchors=anchors,
    )
    return Detector(backbone, neck, head, config)


def normalize_config(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """Returns a validated plain-dict copy of a model config with defaults filled in.

    Raises:
        ConfigError: For unknown keys, a missing component, bad levels or anchor counts.
    """
    plain = plain_mapping(cfg)
    unknown = sorted(set(plain) - set(CONFIG_KEYS))
    if unknown:
        raise ConfigError(
            f"unknown model config key(s) {unknown}; valid keys: {', '.join(CONFIG_KEYS)}"
        )
    config = {**copy.deepcopy(CONFIG_DEFAULTS), **plain}
    for part in COMPONENTS:
        node = config.get(part)
        if isinstance(node, str):
            node = {"name": node}
        if not isinstance(node, dict) or "name" not in node:
            raise ConfigError(
                f"model config needs {part}: {{name: ...}} naming one of "
                f"{', '.join(COMPONENTS[part].names())}; got {node!r}"
            )
        config[part] = node
    config["levels"] = check_levels(config["levels"])
    config["unused_levels"] = check_unused_levels(config["unused_levels"])
    config["anchors_per_level"] = check_anchors_per_level(config["anchors_per_level"])
    for key in ("depth_multiple", "width_multiple"):
        value = config[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
            raise ConfigError(f"{key} must be a positive number, got {value!r}")
    return config


def plain_mapping(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """A config node (DictConfig or mapping) as a new plain dict (`yoloz.plain.to_plain`).

    Raises:
        ConfigError: If ``cfg`` is not a mapping.
    """
    plain = to_plain(cfg)
    if not isinstance(plain, dict):
        raise ConfigError(f"model config must be a mapping, got {type(cfg).__name__}")
    return plain


def size_divisibility(cfg: Mapping[str, Any] | None = None) -> int:
    """The input multiple of the detector a model config builds, before it is built.

    `Detector.size_divisibility` of ``build_model_from_config(cfg, ...)``: the same formula
    (`yoloz.models.detector.size_divisibility_of`) over the maps the builder asks the backbone
    for (``input_levels(levels, unused_levels)``), so 32 for ``[2, 3, 4]`` as for ``[3, 4, 5]``,
    and 16 for ``[2, 3, 4]`` with ``unused_levels: drop``. Commands that build a data module
    before the model pass it as its stride.

    Args:
        cfg: A model config (see the module docstring); only ``levels`` and ``unused_levels``
            matter. None: the default levels.

    Raises:
        ConfigError: For a non-mapping or invalid levels.
    """
    plain = plain_mapping(cfg if cfg is not None else {})
    levels = check_levels(plain.get("levels", CONFIG_DEFAULTS["levels"]))
    unused = plain.get("unused_levels", CONFIG_DEFAULTS["unused_levels"])
    return size_divisibility_of([*input_levels(levels, unused), *levels])


def check_img_size(img_size: int, multiple: int) -> int:
    """``img_size`` as an int, when it is a multiple of the model's input multiple.

    Raises:
        ConfigError: If it is not (``img_size must be a multiple of 32, got 100``).
    """
    size = int(img_size)
    if size % int(multiple):
        raise ConfigError(f"img_size must be a multiple of {multiple}, got {size}")
    return size


def build_component(part: str, node: Mapping[str, Any], **provided: Any) -> Any:
    """Builds one registered component from its config node plus the values the builder derives.

    Raises:
        RegistryError: If the name is not registered.
        ConfigError: If the node sets a derived value or an option the component lacks.
    """
    registry = COMPONENTS[part]
    name = node["name"]
    constructor = registry.get(name)
    options = {key: value for key, value in node.items() if key != "name"}
    derived = sorted(set(options) & set(provided))
    if derived:
        raise ConfigError(
            f"{part} {name!r}: {derived} are derived from the model config and cannot be set "
            f"in the {part} node"
        )
    parameters = inspect.signature(constructor).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    allowed = [key for key in parameters if key not in provided and key != "self"]
    unknown = sorted(set(options) - set(allowed))
    if unknown and not takes_any:
        raise ConfigError(
            f"{part} {name!r} has no option(s) {unknown}; its options: "
            f"{', '.join(allowed) if allowed else '(none)'}"
        )
    return constructor(**provided, **options)


#: The config group of the model scales: ``conf/scale/<name>.yaml``, one per scale.
SCALE_GROUP = "scale"


@dataclasses.dataclass(frozen=True)
class Scale:
    """One model scale of ``conf/scale/``: YOLOv5's depth and width multiples, and the next's.

    Attributes:
        name: The scale letter (``n``, ``s``, ``m``, ``l``, ``x``), the file's name.
        depth_multiple: Depth multiple of the scale's presets (``yolov5_<name>``).
        width_multiple: Width multiple of the scale's presets.
        next_depth_multiple: The next scale's depth multiple (the study's "deep" variant; past
            the largest scale the study extrapolates).
        next_width_multiple: The next scale's width multiple (the "wide" variant).
    """

    name: str
    depth_multiple: float
    width_multiple: float
    next_depth_multiple: float
    next_width_multiple: float


@functools.cache
def scales() -> tuple[Scale, ...]:
    """The scales of ``conf/scale/``, smallest first (by width multiple, then depth).

    The table of the n/s/m/l/x multiples: the ``scale=`` group of the study overlays; the
    report names a run's scale from it. The presets (``conf/model/*_<scale>.yaml``) and the
    study's ``conf/model/multiples/`` state the same numbers, and the tests hold them to it.

    Raises:
        ConfigError: If a scale file's keys or name do not match `Scale`.
    """
    table = [_read_scale(name) for name in config_options(SCALE_GROUP)]
    return tuple(sorted(table, key=lambda scale: (scale.width_multiple, scale.depth_multiple)))


def _read_scale(name: str) -> Scale:
    """One ``conf/scale/<name>.yaml`` as a `Scale`."""
    values = read_option(SCALE_GROUP, name)
    fields = [field.name for field in dataclasses.fields(Scale)]
    if sorted(values) != sorted(fields) or values["name"] != name:
        raise ConfigError(
            f"{SCALE_GROUP}/{name}.yaml: needs exactly {', '.join(fields)} with name {name!r}, "
            f"got {values}"
        )
    multiples = {key: float(values[key]) for key in fields if key != "name"}
    return Scale(name=name, **multiples)


def list_models() -> list[str]:
    """Returns the preset names in ``conf/model/`` (e.g. ``yolov5_s``, ``yoloz_s``).

    The presets of the plugins' config packages (`yoloz.plugins.searchpath`) are included.
    """
    return group_options(MODEL_GROUP)


def component_configs(part: str) -> list[str]:
    """Returns the config options of a component group (``conf/model/<part>/*.yaml``)."""
    return group_options(f"{MODEL_GROUP}/{part}")


def component_plugins(cfg: Mapping[str, Any]) -> dict[str, str]:
    """The plugin module that registered each component of a model config, yoloz's own left out.

    ``{"neck": "mylab.necks"}`` for a model whose neck a plugin registered; a checkpoint keeps
    it, so loading it where the plugin is missing names the module (`require_plugins`).

    Raises:
        ConfigError: For a config without its components; RegistryError for an unknown name.
    """
    config = normalize_config(cfg)
    owners = {part: COMPONENTS[part].owner(config[part]["name"]) for part in COMPONENTS}
    return {part: owner for part, owner in owners.items() if not is_builtin(owner)}


def require_plugins(cfg: Mapping[str, Any], plugins: Mapping[str, str] | None) -> None:
    """Imports the plugin of each component that ``plugins`` records and no registry holds.

    Args:
        cfg: A model config (see the module docstring).
        plugins: What `component_plugins` recorded when the model was trained (``{part:
            module}``); None or empty for yoloz's own components.

    Raises:
        PluginError: ``neck 'mynet' is registered by the plugin mylab.necks, which is not
            installed (...): install its package, or name it in plugins: [mylab.necks]``.
    """
    for part, module in (plugins or {}).items():
        node = plain_mapping(cfg).get(part)
        name = node.get("name") if isinstance(node, Mapping) else node
        if part not in COMPONENTS or name is None or name in COMPONENTS[part]:
            continue
        try:
            import_plugin(str(module), "recorded in the checkpoint")
        except PluginError as exc:
            raise PluginError(
                f"{part} {name!r} is registered by the plugin {module}, which cannot be "
                f"imported here ({exc.__cause__ or exc}): install its package, or put it on the "
                f"path and name it in plugins: [{module}]"
            ) from None
        if name not in COMPONENTS[part]:
            raise PluginError(f"the plugin {module} registers no {part} {name!r} any more")


def model_config(preset: str, **overrides: Any) -> dict[str, Any]:
    """Composes a preset through Hydra and applies overrides; returns the plain model config.

    Args:
        preset: A name from :func:`list_models`.
        **overrides: Any of ``backbone``, ``neck``, ``head`` (a name, or a mapping of options,
            with or without a new ``name``), ``levels``, ``anchors_per_level``, ``anchors``,
            ``depth_multiple``, ``width_multiple``.

    Raises:
        ConfigError: For an unknown preset or override key (naming the valid ones).
    """
    presets = list_models()
    if preset not in presets:
        close = difflib.get_close_matches(str(preset), presets, n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        raise ConfigError(f"unknown model preset {preset!r}.{hint} Presets: {', '.join(presets)}")
    unknown = sorted(set(overrides) - set(OVERRIDE_KEYS))
    if unknown:
        raise ConfigError(f"unknown model override(s) {unknown}; valid: {', '.join(OVERRIDE_KEYS)}")
    group_overrides: list[str] = []
    component_updates: dict[str, dict[str, Any]] = {}
    for part in COMPONENTS:
        if part not in overrides:
            continue
        value = overrides[part]
        node = {"name": value} if isinstance(value, str) else plain_mapping(value)
        name = node.get("name")
        if name is not None and name in component_configs(part):
            group_overrides.append(f"{MODEL_GROUP}/{part}={name}")
            node.pop("name")
        component_updates[part] = node
    composed = compose(f"{MODEL_GROUP}/{preset}", group_overrides)
    config = plain_mapping(composed[MODEL_GROUP])
    for part, node in component_updates.items():
        if "name" in node:  # a registered component without a config file of its own
            config[part] = node
        else:
            config[part].update(node)
    for key in CONFIG_DEFAULTS:
        if key in overrides:
            value = overrides[key]
            config[key] = list(value) if key == "levels" else value
    return config


def build_model(preset: str, num_classes: int, **overrides: Any) -> Detector:
    """Builds a detector from a preset in ``conf/model/``.

    Example::

        model = yoloz.build_model("yolov5_s", num_classes=4, neck="bifpn", levels=[2, 3, 4])

    Args:
        preset: A name from :func:`list_models`.
        num_classes: Number of classes.
        **overrides: See :func:`model_config`.
    """
    return build_model_from_config(model_config(preset, **overrides), num_classes)
