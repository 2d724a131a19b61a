"""The one place that knows Hydra: the config module, resolvers, composition and option files.

Every other part of yoloz asks this module: the model builder composes presets with
:func:`compose`, the commands run through :func:`run_hydra` (after :func:`normalise_overrides`
rewrote their conveniences) and read the running job with :func:`hydra_job`, and tools list a
group with :func:`config_options`. :func:`register_schemas` stores `yoloz.schema`'s typed nodes
in Hydra's ConfigStore, and :func:`check_overrides` turns a misspelled ``hyp.*``/``module.*``
override, a misspelled top-level key (``img_sise=320``) or ``trainer.*`` key
(``trainer.max_epoch=3``) into one line naming the close matches, and so does an unknown
option of a config group (``model=yolov5_q``; in :func:`compose` and :func:`run_hydra`, before
Hydra composes). :func:`command_groups` and :func:`command_keys` tell a command's help what it can
be given. Checking a command line imports neither PyTorch nor Lightning. The config packages of
the installed plugins (`yoloz.plugins`) are on Hydra's search path (`PluginSearchPath`), and
every composed job imports the modules its ``plugins`` key lists.

The config tree ``conf/`` is installed as the package ``yoloz.conf`` (see pyproject.toml), so the
same code finds it in editable and regular installs. Its files are read as plain YAML by
`yoloz.schema.read_config` (the schema's defaults come from them; :func:`read_config` here is the
same function): this module imports `yoloz.schema`, which imports nothing of this one.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

from yoloz.errors import ConfigError, report_errors, unknown_key_error
from yoloz.plugins import CONFIG_KEY as PLUGINS_KEY
from yoloz.plugins import import_plugins, searchpath
from yoloz.schema import (
    CONFIG_MODULE,
    check_key,
    check_value,
    hyp_schema,
    module_schema,
    read_config,
)

#: The config tree's package (`yoloz.schema.CONFIG_MODULE`) as a Hydra search path.
CONFIG_PATH = f"pkg://{CONFIG_MODULE}"
#: Hydra's compatibility level for every command, composition and test.
VERSION_BASE = "1.3"
RESOLVER_NAMESPACE = "yoloz"


def cuda_available() -> bool:
    """Whether a CUDA device can be used."""
    import torch

    return bool(torch.cuda.is_available())


def _on_gpu(gpu_value: Any, cpu_value: Any) -> Any:
    return gpu_value if cuda_available() else cpu_value


def _if(condition: Any, then_value: Any, else_value: Any) -> Any:
    if not isinstance(condition, bool):
        raise ValueError(f"yoloz.if needs true or false first, got {condition!r}")
    return then_value if condition else else_value


def register_resolvers() -> None:
    """Registers yoloz's OmegaConf resolvers and Hydra schemas (idempotent).

    :func:`compose` and :func:`run_hydra` call it; code composing ``conf/`` with Hydra's own API
    calls it first (the tree needs the resolvers and `register_schemas`' nodes).
    ``${yoloz.on_gpu:A,B}`` is ``A`` when a CUDA device is present, else ``B``; configs use it for
    values that follow the machine (loader workers, precision, cuDNN benchmark), never in a
    defaults list: choices of config files are made by the commands, which print them.
    ``${yoloz.if:C,A,B}`` is ``A`` when ``C`` is true, else ``B`` (``C`` a boolean, e.g.
    ``${plots}``): a value that follows a switch of the command.
    """
    from omegaconf import OmegaConf

    for short, resolver in (("on_gpu", _on_gpu), ("if", _if)):
        name = f"{RESOLVER_NAMESPACE}.{short}"
        if not OmegaConf.has_resolver(name):
            OmegaConf.register_new_resolver(name, resolver)
    register_schemas()
    register_plugin_searchpath()


@contextlib.contextmanager
def _config_module() -> Iterator[None]:
    """Initialises Hydra on ``yoloz.conf``; restores an already running Hydra afterwards."""
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    global_hydra = GlobalHydra.instance()
    running = global_hydra.hydra if global_hydra.is_initialized() else None
    if running is not None:
        global_hydra.clear()
    try:
        with initialize_config_module(CONFIG_MODULE, version_base=VERSION_BASE):
            yield
    finally:
        if running is not None:
            GlobalHydra.instance().clear()
            GlobalHydra.instance().initialize(running)


def compose(name: str, overrides: Sequence[str] = ()) -> Any:
    """Composes a config of the packaged tree with Hydra's compose API (no chdir, no logging).

    Works inside a running Hydra application too (its state is restored afterwards). The
    plugins' config packages are on the search path (`PluginSearchPath`), and the modules the
    config lists under ``plugins`` are imported (`yoloz.plugins.import_plugins`).

    Args:
        name: Config name relative to ``conf/`` (``"train"``, ``"test"``, ``"model/yolov5_s"``).
        overrides: Hydra overrides, as on a command line.

    Returns:
        The composed ``DictConfig``.
    """
    from hydra import compose as hydra_compose
    from hydra.errors import ConfigCompositionException

    register_resolvers()
    check_overrides(name, overrides)
    with _config_module():
        try:
            cfg = hydra_compose(config_name=name, overrides=list(overrides))
        except ConfigCompositionException as exc:
            error = _schema_error(str(exc))
            if error is None:
                raise
            raise error from None
    import_plugins(cfg.get(PLUGINS_KEY))
    return cfg


def _schema_error(message: str) -> Exception | None:
    """Hydra's error for an unknown key of a schema node in a config file, as one line."""
    import re

    found = re.search(r"Key '[^']+' not in '\w+Schema'\s+full_key: (\S+)", message)
    if found is None:
        return None
    where = re.match(r"In '([^']+)'", message)
    try:
        check_key(found.group(1))
    except ConfigError as exc:
        return ConfigError(f"{where.group(1)}.yaml: {exc}" if where else str(exc))
    return None


def config_options(group: str) -> list[str]:
    """The option names of a config group (``"model"`` -> ``["yolov5_l", ...]``), sorted."""
    folder = resources.files(CONFIG_MODULE).joinpath(*group.split("/"))
    if not folder.is_dir():
        return []
    return sorted(
        item.name[: -len(".yaml")]
        for item in folder.iterdir()
        if item.is_file() and item.name.endswith(".yaml")
    )


def read_option(group: str, option: str) -> dict[str, Any]:
    """One option file of a group as a plain dict (safe YAML; e.g. ``("hyp", "scratch_low")``)."""
    return read_config(f"{group}/{option}")


#: The group of the typed schemas (`yoloz.schema`) in Hydra's config store.
SCHEMA_GROUP = "schema"


def register_schemas() -> None:
    """Stores the typed ``hyp`` and ``module`` schemas in Hydra's ConfigStore (idempotent).

    They are ``schema/hyp`` and ``schema/module`` (packages ``hyp`` and ``module``): the
    dataclasses of `yoloz.schema` holding the packaged defaults. ``conf/train.yaml`` lists them
    first in its defaults list, so the nodes are typed and closed before any file merges in.
    """
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for node, make in (("hyp", hyp_schema), ("module", module_schema)):
        store.store(group=SCHEMA_GROUP, name=node, node=make(), package=node)


def _schema_nodes(name: str) -> list[str]:
    """The schema nodes a primary config attaches (``schema/<node>`` in its defaults list)."""
    try:
        entries = read_config(name).get("defaults") or []
    except FileNotFoundError:
        return []
    prefix = f"{SCHEMA_GROUP}/"
    return [e[len(prefix) :] for e in entries if isinstance(e, str) and e.startswith(prefix)]


def check_overrides(name: str, overrides: Sequence[str]) -> None:
    """Checks the overrides of schema nodes (``hyp.*``, ``module.*``) before Hydra sees them.

    Hydra would reject ``hyp.lr=0.02`` with a message of several lines, and a non-struct node
    would silently accept ``+hyp.mosiac=0``; here both are one line naming the close match.
    Top-level keys (``img_sise=320``) and ``trainer.*`` keys (``trainer.max_epoch=3``) that are
    changed (no ``+``) are checked against the config tree (`_tree_keys`): Hydra's own message
    is several lines and suggests ``+key=``, which adds a key nothing reads. The option chosen
    for a config group (``model=yolov5_q``, each value of a sweep ``model=a,b`` or a list
    ``callbacks=[a,b]``) must be one of the group's (`group_options`, the plugins' config
    packages and a given ``hydra.searchpath`` included); Hydra's message would be twenty lines.
    A plugin's option that has the name of one of yoloz's is an error (`check_plugin_options`):
    yoloz's tree comes first on the search path, so Hydra would silently use yoloz's file.
    Overrides Hydra cannot parse, other sweeps and interpolations are left to Hydra.

    Args:
        name: The primary config; only the nodes its defaults list types are checked.
        overrides: Hydra overrides, as on a command line.

    Raises:
        ConfigError: ``unknown key hyp.mosiac; did you mean hyp.mosaic?``, or a value of the
            wrong type (``hyp.lr0=abc: Value 'abc' of type 'str' could not be converted ...``),
            or ``unknown key img_sise; did you mean img_size?``, or ``unknown option
            model=yolov5_q; did you mean yolov5_n or yolov5_s? model has: yolov5_l, ...``,
            or a plugin option shadowed by one of yoloz's.
    """
    nodes = _schema_nodes(name)
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    given = given_searchpath(overrides)
    check_plugin_options(given)
    for text in overrides:
        try:
            override = parser.parse_override(text)
        except HydraException:
            continue
        key = override.key_or_group
        if override.package is None and override.type in (OverrideType.CHANGE, OverrideType.DEL):
            value = text.partition("=")[2] if "=" in text else None
            _check_tree_key(name, key, value, tuple(given))
        if not override.is_delete():
            _check_choice(key, override.get_key_element(), _chosen_options(override), given)
        if override.package is not None or key.partition(".")[0] not in nodes or "." not in key:
            continue
        check_key(key)
        if override.is_delete():
            raise ConfigError(
                f"{text}: {key} cannot be deleted (its schema fixes the keys; set it)"
            )
        if override.is_sweep_override():
            continue
        value = override.value()
        if not (isinstance(value, str) and "${" in value):
            check_value(key, value, text)


#: Keys users bring from YOLOv5 and other trainers, and the key that means it here.
KEY_ALIASES = {
    "epochs": "trainer.max_epochs",
    "max_epochs": "trainer.max_epochs",
    "img": "img_size",
    "imgsz": "img_size",
    "batch": "batch_size",
    "weights": "init_from",
    "device": "trainer.devices",
    "devices": "trainer.devices",
    "latency_images": "latency.num_images",
    "latency_warmup": "latency.warmup",
    "latency_channels_last": "latency.channels_last",
}


def alias_error(name: str, key: str, value: str | None = None) -> ConfigError | None:
    """``epochs=2``: the one-line error naming the key meant (`KEY_ALIASES`), if ``name`` has it.

    Args:
        name: The primary config (the alias must name one of its keys).
        key: The key as written (``epochs``).
        value: Its value, for the suggested override (``trainer.max_epochs=2``).
    """
    meant = KEY_ALIASES.get(key)
    known = _tree_keys(name)
    if meant is None or not known or meant.partition(".")[0] not in known[""]:
        return None
    shown = f"{meant}={value}" if value is not None else meant
    return ConfigError(f"unknown key {key}; did you mean {shown}?")


#: YOLOv5's command-line flags and the override each stands for (per primary config where the
#: commands differ); a flag whose key the command lacks is left to Hydra's parser.
YOLOV5_FLAGS: dict[str, str | dict[str, str]] = {
    "--epochs": "trainer.max_epochs",
    "--img": "img_size",
    "--img-size": "img_size",
    "--imgsz": "img_size",
    "--weights": {"train": "init_from", "": "ckpt"},
    "--batch-size": {"export": "batch", "": "batch_size"},
    "--batch": {"export": "batch", "": "batch_size"},
    "--data": "data",
    "--hyp": "hyp",
    "--workers": "workers",
    "--seed": "seed",
    "--resume": "resume",
    "--device": {"train": "trainer.devices", "": "device"},
    "--freeze": "module.freeze",
    "--single-cls": "data.single_cls",
    "--source": "source",
    "--conf-thres": "conf_thres",
    "--iou-thres": "iou_thres",
    "--max-det": "max_det",
    "--half": "half",
    "--include": "format",
    "--save-txt": "save_txt",
    "--save-conf": "save_conf",
}
#: Flags YOLOv5 gives without a value, and the value they stand for.
SWITCHES = ("--half", "--single-cls", "--save-txt", "--save-conf", "--resume")


def foreign_flag_key(name: str, flag: str) -> str | None:
    """The key of command ``name`` that YOLOv5's ``flag`` stands for (None: not one of ours)."""
    entry = YOLOV5_FLAGS.get(flag)
    if isinstance(entry, dict):
        entry = entry.get(name, entry.get(""))
    known = _tree_keys(name)
    if entry is None or not known or entry.partition(".")[0] not in known[""]:
        return None
    return entry


def check_foreign_flags(name: str, arguments: Sequence[str]) -> None:
    """Raises a one-line `ConfigError` for a YOLOv5 flag (``--epochs 2``), naming the override.

    Hydra's parser would answer "unrecognized arguments" and its usage; users of YOLOv5 type its
    flags first, so the error says which override this command takes instead.

    Args:
        name: The primary config.
        arguments: The command line after the program name.
    """
    for k, arg in enumerate(arguments):
        flag, sep, value = arg.partition("=")
        key = foreign_flag_key(name, flag) if flag.startswith("--") else None
        if key is None:
            continue
        if not sep:
            following = arguments[k + 1] if k + 1 < len(arguments) else ""
            if following and not following.startswith("-") and "=" not in following:
                value = following
            elif flag in SWITCHES:
                value = "true"
            else:
                value = "..."
        raise ConfigError(f"{flag} is YOLOv5's flag; here: {key}={value}")


def check_group_keys(name: str, overrides: Sequence[str]) -> None:
    """Raises a one-line `ConfigError` for a misspelled key inside a config group's node.

    The keys below a group (``model.levels``, ``data.path``, ``latency.num_images``) depend on
    the options chosen, so the config is composed (the first job of a sweep: its sweeps left
    out) and an override Hydra cannot apply becomes ``unknown key model.levls; did you mean
    model.levels?``. Composition fails only here when the key is unknown; any other failure is
    left to the run, which reports it.

    Args:
        name: The primary config.
        overrides: Hydra overrides, as on a command line.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import OverrideType
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    nodes = {*_schema_nodes(name), *TREE_NODES, "hydra"}
    plain: list[str] = []
    suspects = False
    for text in overrides:
        try:
            override = parser.parse_override(text)
        except HydraException:
            return  # Hydra reports it
        if override.is_sweep_override():
            continue
        key = override.key_or_group
        if (
            override.type == OverrideType.CHANGE
            and override.package is None
            and "." in key
            and key.partition(".")[0] not in nodes
        ):
            suspects = True
        plain.append(text)
    if suspects:
        _compose_for_unknown_keys(name, plain)


def _compose_for_unknown_keys(name: str, overrides: list[str]) -> None:
    import re

    from hydra import compose as hydra_compose
    from omegaconf import OmegaConf

    register_resolvers()
    with _config_module():
        try:
            hydra_compose(config_name=name, overrides=overrides)
            return
        except Exception as exc:  # noqa: BLE001 - only "could not override" is ours
            found = re.match(r"Could not override '([^']+)'", str(exc))
        if found is None:
            return
        dotted = found.group(1)
        others = [o for o in overrides if o.partition("=")[0] != dotted]
        try:
            cfg = hydra_compose(config_name=name, overrides=others)
        except Exception:  # noqa: BLE001
            return
    parent, _, child = dotted.rpartition(".")
    while parent and OmegaConf.select(cfg, parent) is None:
        parent, _, child = parent.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if not OmegaConf.is_dict(node) or child in node:
        return
    raise unknown_key_error(parent, child, sorted(str(k) for k in node))


def _chosen_options(override: Any) -> list[Any]:
    """The option names an override chooses: its value, a list's items or a choice sweep's."""
    from hydra.core.override_parser.types import ChoiceSweep

    if override.is_sweep_override():
        value = override.value()
        return list(value.list) if isinstance(value, ChoiceSweep) else []
    value = override.value()
    return list(value) if isinstance(value, list) else [value]


def _check_choice(
    group: str, key: str, chosen: Sequence[Any], extra_searchpath: Sequence[str] = ()
) -> None:
    """Raises a one-line `ConfigError` when ``group`` is a config group and an option is unknown.

    A key that is no group (``img_size``, ``model.levels``) has no options and passes; so do
    ``null`` (no option) and interpolations, which Hydra resolves. ``key`` is the override's
    key as written (``model/multiples@model``); ``extra_searchpath`` holds the command line's
    own ``hydra.searchpath`` entries.
    """
    options = group_options(group, extra_searchpath) if "." not in group else []
    if not options:
        return
    for option in chosen:
        if option is None or (isinstance(option, str) and "${" in option):
            continue
        if str(option) not in options:
            raise unknown_option_error(key, str(option), options)


def unknown_option_error(key: str, option: str, options: Sequence[str]) -> ConfigError:
    """``unknown option model=yolov5_q; did you mean yolov5_x or yolov5_s? model has: ...``.

    Args:
        key: The group as the override names it (``model``, ``model/multiples@model``).
        option: The unknown option.
        options: The group's options.
    """
    import difflib

    close = difflib.get_close_matches(option, options, n=2, cutoff=0.6)
    hint = f"; did you mean {' or '.join(close)}?" if close else ";"
    group = key.partition("@")[0]
    return ConfigError(f"unknown option {key}={option}{hint} {group} has: {', '.join(options)}")


@functools.cache
def _repository(extra: tuple[str, ...] = ()) -> Any:
    """Hydra's view of the config tree: yoloz's files, Hydra's own and its plugins' configs.

    The yoloz plugins' config packages are on it (`PluginSearchPath`); ``extra`` are more
    entries (a command line's ``hydra.searchpath``), before the structured configs, where
    Hydra puts them.
    """
    from hydra._internal.config_repository import ConfigRepository
    from hydra._internal.utils import create_config_search_path

    register_plugin_searchpath()
    search_path = create_config_search_path(CONFIG_PATH)
    if extra:
        last = search_path.get_path().pop(-1)
        for path in extra:
            search_path.append(PLUGIN_PROVIDER, path)
        search_path.append(last.provider, last.path)
    return ConfigRepository(search_path)


def group_options(group: str, extra_searchpath: Sequence[str] = ()) -> list[str]:
    """The options Hydra offers for a config group, sorted (none for a key that is no group).

    Unlike :func:`config_options` (the tree's own files), these include Hydra's and its plugins'
    configs (``hydra/launcher`` offers ``basic`` and ``joblib`` beside ``parallel``), those of
    the yoloz plugins' config packages (`yoloz.plugins.searchpath`) and of
    ``extra_searchpath`` (a command line's ``hydra.searchpath``).
    """
    from hydra.core.object_type import ObjectType

    repository = _repository(tuple(extra_searchpath))
    if not repository.group_exists(group):
        return []
    return sorted(repository.get_group_options(group, results_filter=ObjectType.CONFIG))


def _plugin_sources(extra_searchpath: Sequence[str] = ()) -> list[Any]:
    """Hydra's config sources of the plugins' config packages and of ``extra_searchpath``."""
    sources = _repository(tuple(extra_searchpath)).get_sources()
    return [source for source in sources if source.provider == PLUGIN_PROVIDER]


def _source_options(source: Any, group: str = "") -> Iterator[str]:
    """Every option of a config source below ``group``, as ``group/option`` (recursively)."""
    from hydra.core.object_type import ObjectType

    prefix = f"{group}/" if group else ""
    for option in source.list(group, results_filter=ObjectType.CONFIG):
        yield f"{prefix}{option}"
    for child in source.list(group, results_filter=ObjectType.GROUP):
        yield from _source_options(source, f"{prefix}{child}")


@functools.cache
def _shadowed_options(extra_searchpath: tuple[str, ...] = ()) -> tuple[tuple[str, str], ...]:
    """``(plugin config package, group/option)`` for each plugin option yoloz also has."""
    own = next(s for s in _repository(extra_searchpath).get_sources() if s.path == CONFIG_MODULE)
    return tuple(
        (f"{source.scheme()}://{source.path}", option)
        for source in _plugin_sources(extra_searchpath)
        for option in _source_options(source)
        if own.is_config(option)
    )


def check_plugin_options(extra_searchpath: Sequence[str] = ()) -> None:
    """Raises a one-line `ConfigError` when a plugin's option has the name of one of yoloz's.

    yoloz's tree comes first on Hydra's search path (`PluginSearchPath`), so the plugin's file
    would never be used, whatever the command line says; a plugin adds options, never replaces
    one. The plugins' config packages and ``extra_searchpath`` (a command line's
    ``hydra.searchpath``) are checked.

    Raises:
        ConfigError: ``the plugin config package pkg://mylab.conf has model/yolov5_n.yaml, the
            name of yoloz's option model=yolov5_n (yoloz's comes first on the search path, so
            the plugin's is never used): rename the plugin's file``.
    """
    for package, option in _shadowed_options(tuple(extra_searchpath)):
        group, _, name = option.rpartition("/")
        builtin = f"{group}={name}" if group else f"primary config {name}"
        raise ConfigError(
            f"the plugin config package {package} has {option}.yaml, the name of yoloz's "
            f"option {builtin} (yoloz's comes first on the search path, so the plugin's is "
            "never used): rename the plugin's file"
        )


#: Hydra's extra config search path (``hydra.searchpath=[pkg://mylab.conf]``).
SEARCHPATH_KEY = "hydra.searchpath"
#: The provider name of the plugins' search path entries (``--info searchpath`` shows it).
PLUGIN_PROVIDER = "yoloz-plugin"


class PluginSearchPath(SearchPathPlugin):
    """Puts the config packages of the installed yoloz plugins on Hydra's search path.

    Each ``yoloz.searchpath`` entry point (`yoloz.plugins.searchpath`) follows yoloz's own tree,
    so a plugin adds options (``model=mynet_n``) and never hides one of yoloz's. Registered
    with Hydra's plugins by `register_plugin_searchpath`; a sweep's worker processes receive it
    with Hydra's state.
    """

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        """Appends ``pkg://<package>`` for each plugin's config package."""
        for path in searchpath():
            search_path.append(provider=PLUGIN_PROVIDER, path=path)


def register_plugin_searchpath() -> None:
    """Registers `PluginSearchPath` with Hydra's plugins (idempotent; before any composition)."""
    from hydra.core.plugins import Plugins

    plugins = Plugins.instance()
    if PluginSearchPath not in plugins.discover(SearchPathPlugin):
        plugins.register(PluginSearchPath)


def given_searchpath(overrides: Sequence[str]) -> list[str]:
    """The entries of a ``hydra.searchpath=[...]`` override (none without one)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    for text in overrides:
        if SEARCHPATH_KEY not in text:
            continue
        try:
            override = parser.parse_override(text)
        except HydraException:
            continue
        value = override.value()
        if override.key_or_group == SEARCHPATH_KEY and isinstance(value, list):
            return [str(v) for v in value]
    return []


def _group_of(entry: str) -> str:
    """A defaults-list key's group (``override /model/multiples@model`` -> ``model/multiples``)."""
    return entry.removeprefix("override ").strip().lstrip("/").partition("@")[0]


def command_groups(name: str, extra: Sequence[str] = ()) -> dict[str, list[str]]:
    """The config groups a command line of the primary config ``name`` chooses from, with options.

    The groups of its defaults list, each followed by the groups its options' defaults lists
    name relative to it (``model`` -> ``model/backbone``, ...), then ``extra`` (groups of Hydra's
    own, such as ``hydra/launcher``, that the command supports). A group placed at a package of
    its own is named as an override names it (``model/multiples@model``). The typed schema nodes
    and Hydra's groups that the file chooses for itself are left out.

    Args:
        name: The primary config (``"train"``, ``"test"``, ``"detect"``, ``"export"``).
        extra: More groups the command supports.

    Returns:
        ``{group: options}``.
    """
    keys = [
        str(key).removeprefix("override ").strip()
        for entry in read_config(name).get("defaults") or []
        if isinstance(entry, dict)
        for key in entry
    ]
    groups: dict[str, list[str]] = {}
    for key in keys:
        if _group_of(key).split("/")[0] not in ("hydra", SCHEMA_GROUP):
            _add_group(groups, key)
    for key in extra:
        groups.setdefault(key, group_options(key))
    return {key: options for key, options in groups.items() if options}


def _add_group(groups: dict[str, list[str]], key: str) -> None:
    """Adds a group (``key`` as an override names it), then the groups its options name."""
    group = _group_of(key)
    if any(_group_of(known) == group for known in groups):
        return
    groups[key] = group_options(group)
    below = []
    for option in config_options(group):
        for entry in read_option(group, option).get("defaults") or []:
            for child in entry if isinstance(entry, dict) else ():
                if not str(child).startswith(("/", "override")):
                    below.append(f"{group}/{_group_of(str(child))}")
    for child in sorted(set(below)):
        _add_group(groups, child)


def command_keys(name: str) -> list[str]:
    """The keys of the primary config ``name`` a command line sets: ``img_size``, ``hyp.*``, ...

    Its schema nodes and own keys (a node as ``node.*``), in file order; ``task_name``, the
    folders' ``paths`` node and Hydra's ``hydra`` node are left out.
    """
    keys = [f"{node}.*" for node in _schema_nodes(name)]
    for key, value in read_config(name).items():
        if key not in ("defaults", "task_name", "paths", "hydra"):
            keys.append(f"{key}.*" if isinstance(value, dict) else str(key))
    return list(dict.fromkeys(keys))


def override_values(overrides: Sequence[str]) -> dict[str, Any]:
    """The values a command line sets, by dotted key (``{"ckpt": "best.ckpt", ...}``).

    Only plain ``key=value`` and ``+key=value`` overrides count: sweeps, deletions, group choices
    with a package and lines Hydra cannot parse are left out; the last value of a key wins.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    parser = OverridesParser.create()
    values: dict[str, Any] = {}
    for text in overrides:
        try:
            override = parser.parse_override(text)
        except HydraException:
            continue
        plain = not (override.is_delete() or override.is_sweep_override())
        if override.package is None and plain:
            values[override.key_or_group] = override.value()
    return values


#: Nodes whose direct keys `check_overrides` checks against every option file of their group.
TREE_NODES = ("trainer",)


def _is_global(text: str) -> bool:
    """Whether an option file's header says ``# @package _global_``."""
    for line in text.splitlines():
        if not line.startswith("#"):
            return False
        if line.lstrip("# ").startswith("@package") and line.split()[-1] == "_global_":
            return True
    return False


def _option_values(group: str, extra_searchpath: tuple[str, ...]) -> Iterator[tuple[bool, dict]]:
    """Each option file of ``group`` as ``(is a global overlay, its values)``.

    yoloz's own files are read as plain YAML; the options of the plugins' config packages and
    of ``extra_searchpath`` through Hydra's config sources (nothing of a plugin is imported).
    """
    from omegaconf import OmegaConf

    for option in config_options(group):
        path = resources.files(CONFIG_MODULE).joinpath(*group.split("/"), f"{option}.yaml")
        text = path.read_text()
        yield _is_global(text), yaml.safe_load(text) or {}
    for source in _plugin_sources(extra_searchpath):
        if not source.is_group(group):
            continue
        for option in _source_options(source, group):
            if option.rpartition("/")[0] != group:
                continue  # an option of a group below
            result = source.load_config(option)
            values = OmegaConf.to_container(result.config, resolve=False) or {}
            yield result.header.get("package") == "_global_", values


@functools.cache
def _packaged_groups(name: str) -> dict[str, str]:
    """The groups of ``name``'s defaults list placed at another node, by group.

    ``{"test_callbacks": "test_callbacks@callbacks"}`` for ``test``: Hydra names such a group
    with its package in an override.
    """
    try:
        primary = read_config(name)
    except FileNotFoundError:
        return {}
    found = {}
    for entry in primary.get("defaults") or []:
        for spec in entry if isinstance(entry, dict) else ():
            group, _, package = str(spec).removeprefix("override ").partition("@")
            if package:
                found[group] = f"{group}@{package}"
    return found


@functools.cache
def _tree_keys(name: str, extra_searchpath: tuple[str, ...] = ()) -> dict[str, frozenset[str]]:
    """The keys a composed config ``name`` can have, read from the tree without composing.

    ``""`` holds the top-level keys: those of the primary file, its defaults groups and schema
    nodes, and the keys every ``# @package _global_`` option of those groups sets (the
    ``experiment``/``hparams_search`` overlays); each of `TREE_NODES` holds the keys of every
    option of its group and those the global overlays set below it. The options of the
    plugins' config packages and of ``extra_searchpath`` (a command line's
    ``hydra.searchpath``) count as yoloz's do.
    """
    try:
        primary = read_config(name)
    except FileNotFoundError:
        return {}
    top = {str(k) for k in primary if k != "defaults"} | set(_schema_nodes(name))
    below: dict[str, set[str]] = {node: set() for node in TREE_NODES}
    groups = []
    for entry in primary.get("defaults") or []:
        if not isinstance(entry, dict):
            continue
        for spec in entry:
            group, _, package = str(spec).removeprefix("override ").partition("@")
            top.add(package.split(".")[0] if package else group.split("/")[0])
            groups.append(group)
    for group in groups:
        for is_global, values in _option_values(group, extra_searchpath):
            if is_global:
                top |= {str(k) for k in values if k != "defaults"}
                for node in TREE_NODES:
                    if isinstance(values.get(node), dict):
                        below[node] |= {str(k) for k in values[node]}
            elif group in below:
                below[group] |= {str(k) for k in values if k != "defaults"}
    return {"": frozenset(top), **{node: frozenset(keys) for node, keys in below.items()}}


@functools.cache
def _trainer_arguments() -> list[str]:
    """The arguments of Lightning's ``Trainer``, read from its source (Lightning stays unloaded).

    Importing Lightning takes seconds, too long for checking a command line; its signature is
    imported only when the source is not where Lightning keeps it.
    """
    import importlib.util

    spec = importlib.util.find_spec("lightning")
    if spec is not None and spec.origin:
        source = Path(spec.origin).parent / "pytorch" / "trainer" / "trainer.py"
        names = _init_arguments(source, "Trainer") if source.is_file() else None
        if names:
            return names
    import inspect

    from lightning.pytorch import Trainer

    return [p for p in inspect.signature(Trainer.__init__).parameters if p != "self"]


def _init_arguments(source: Path, class_name: str) -> list[str] | None:
    """The argument names of ``class_name.__init__`` in a Python file (None if not found)."""
    import ast

    for node in ast.parse(source.read_text()).body:
        if not (isinstance(node, ast.ClassDef) and node.name == class_name):
            continue
        for item in node.body:
            if isinstance(item, ast.FunctionDef) and item.name == "__init__":
                args = [*item.args.posonlyargs, *item.args.args, *item.args.kwonlyargs]
                return [a.arg for a in args if a.arg != "self"]
    return None


def _check_tree_key(
    name: str, key: str, value: str | None = None, extra_searchpath: tuple[str, ...] = ()
) -> None:
    """Raises a one-line `ConfigError` for an unknown top-level or `TREE_NODES` key.

    ``value`` (as written) completes the suggestion for a key of another trainer
    (`alias_error`: ``epochs=2`` -> ``trainer.max_epochs=2``); ``extra_searchpath`` holds the
    command line's own ``hydra.searchpath`` entries, whose options' keys count too.
    """
    known = _tree_keys(name, extra_searchpath)
    root, _, rest = key.partition(".")
    if not known or "/" in key or root == "hydra":
        return
    if root not in known[""]:
        packaged = _packaged_groups(name).get(key)
        if packaged is not None:
            raise ConfigError(f"{key} is a group placed at a node: choose it as {packaged}=OPTION")
        raise alias_error(name, key, value) or unknown_key_error("", root, sorted(known[""]))
    if root not in known or not rest:
        return
    child = rest.split(".")[0]
    if child in known[root]:
        return
    if root == "trainer" and child in _trainer_arguments():
        raise ConfigError(
            f"trainer.{child} is a Trainer argument that conf/trainer does not set: "
            f"add it with +trainer.{child}=..."
        )
    choices = set(known[root]) | (set(_trainer_arguments()) if root == "trainer" else set())
    raise unknown_key_error(root, child, sorted(choices))


@contextlib.contextmanager
def _command_line(arguments: Sequence[str]) -> Iterator[None]:
    """Hands ``arguments`` to Hydra's command-line parser, restoring ``sys.argv`` afterwards."""
    saved = sys.argv
    sys.argv = [saved[0], *arguments]
    try:
        yield
    finally:
        sys.argv = saved


def run_hydra(
    name: str, task: Callable[[Any], Any], arguments: Sequence[str] | None = None
) -> None:
    """Runs ``task(cfg)`` as a Hydra application on config ``name``.

    Hydra's command line works as usual: ``--multirun``, ``--cfg job``, sweeps, launchers. The
    plugins' config packages are on Hydra's search path (`PluginSearchPath`) and each job
    imports the modules its config lists under ``plugins`` first (`_importing_plugins`).

    Args:
        name: The primary config (``"train"``, ``"test"``, ``"detect"``).
        task: The task function; it receives the composed config of each job.
        arguments: The command line after the program name (default ``sys.argv[1:]``), already
            normalised by the command.
    """
    import hydra

    register_resolvers()
    arguments = list(sys.argv[1:] if arguments is None else arguments)
    report_errors(check_overrides)(name, command_line_overrides(arguments))
    main = hydra.main(version_base=VERSION_BASE, config_path=CONFIG_PATH, config_name=name)(
        _discarding_an_unused_run_folder(_importing_plugins(task))
    )
    with _command_line(arguments):
        main()


def _importing_plugins(task: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``task``, after importing the modules its config lists under ``plugins``.

    Every job imports them, in the process that runs it (a sweep's joblib or submitit worker
    included), before anything is built; a module that fails is one line and exit status 2.
    """

    @functools.wraps(task)
    def job(cfg: Any) -> Any:
        report_errors(import_plugins)(cfg.get(PLUGINS_KEY))
        return task(cfg)

    return job


#: When this process started (a run folder whose files are all newer is this process's own).
PROCESS_START = time.time()


def _discarding_an_unused_run_folder(task: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``task``, removing the run folder Hydra made when the task fails before using it.

    A failed command (a missing data folder, an unreadable ``resume=``) would otherwise leave a
    folder holding only Hydra's ``.hydra/`` and the job's log. A folder with anything else in
    it, or with a file older than this process (a folder the user pointed at), is kept.
    """

    @functools.wraps(task)
    def job(cfg: Any) -> Any:
        try:
            return task(cfg)
        except SystemExit as exc:
            if exc.code not in (0, None):
                remove_unused_run_folder()
            raise

    return job


def remove_unused_run_folder() -> bool:
    """Removes the running Hydra job's folder if it holds only Hydra's files of this process."""
    import shutil

    job = hydra_job()
    if job is None or not job.runtime.output_dir:
        return False
    folder = Path(job.runtime.output_dir)
    hydra_files = {job.output_subdir or ".hydra", f"{job.job.name}.log"}
    if not folder.is_dir() or any(p.name not in hydra_files for p in folder.iterdir()):
        return False
    files = [p for p in folder.rglob("*") if p.is_file()]
    if any(p.stat().st_mtime < PROCESS_START - 1 for p in files):
        return False
    shutil.rmtree(folder, ignore_errors=True)
    return True


def hydra_job() -> Any | None:
    """The running Hydra job's own config (``HydraConfig``), or None outside a Hydra application.

    Commands and tasks read the job's overrides, folders and run mode through it.
    """
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def is_multirun() -> bool:
    """Whether the running Hydra job is one job of a sweep (``--multirun``)."""
    from hydra.types import RunMode

    job = hydra_job()
    return job is not None and job.mode == RunMode.MULTIRUN


def command_line_overrides(arguments: Sequence[str]) -> list[str]:
    """The overrides of a Hydra command line (its flags and their values left out).

    Parsed with the parser `hydra.main` itself uses, so ``--cfg job`` or ``--info config`` are
    told apart from overrides exactly as Hydra does.
    """
    import io

    from hydra._internal.utils import get_args_parser

    try:
        with contextlib.redirect_stderr(io.StringIO()):
            known, extra = get_args_parser().parse_known_args(list(arguments))
    except SystemExit:  # a bad command line: Hydra reports it itself
        return []
    return [*known.overrides, *(a for a in extra if not a.startswith("-"))]


#: ``data=<file>`` is a YOLO ``data.yaml`` when the value ends so (or names an existing file).
DATA_FILE_SUFFIXES = (".yaml", ".yml")
#: The data option and key a ``data=<file>`` override becomes (``data=yolo data.path=<file>``).
DATA_FILE_OPTION = "yolo"
DATA_FILE_KEY = "path"
#: The sliced-inference node of ``yoloz-detect`` and ``yoloz-test`` (``slice=true``).
SLICE_KEY = "slice"


def normalise_overrides(overrides: Sequence[str]) -> list[str]:
    """Rewrites command-line conveniences into plain Hydra overrides.

    ``data=<path>.yaml`` (or any existing file) becomes ``data=yolo data.path=<absolute path>``;
    ``slice=true`` / ``slice=false`` become ``slice.enabled=...`` (the switch of the sliced
    inference node, which keeps its other keys settable: ``slice=true slice.size=320``);
    everything else passes through unchanged.

    Args:
        overrides: Command-line arguments after the program name.

    Returns:
        The overrides Hydra receives.
    """
    out: list[str] = []
    for arg in overrides:
        key, sep, value = arg.partition("=")
        if sep and key in ("data", "+data") and _looks_like_file(value):
            path = Path(value).expanduser()
            out.append(f"data={DATA_FILE_OPTION}")
            out.append(f"data.{DATA_FILE_KEY}={_quote(str(path.resolve()))}")
        elif sep and key == SLICE_KEY and value.strip().lower() in ("true", "false"):
            out.append(f"{SLICE_KEY}.enabled={value.strip().lower()}")
        else:
            out.append(arg)
    return out


def _looks_like_file(value: str) -> bool:
    return value.lower().endswith(DATA_FILE_SUFFIXES) or (
        ("/" in value or os.sep in value) and Path(value).expanduser().is_file()
    )


def _quote(value: str) -> str:
    """Quotes a value for Hydra's override grammar when it holds special characters."""
    if any(c in value for c in " ,=[]{}()'\"\\:$"):
        escaped = value.replace("\\", "\\\\").replace("'", "\\'")
        return f"'{escaped}'"
    return value


def required(cfg: Any, key: str, usage: str) -> Any:
    """Returns ``cfg[key]``, or raises a one-line `ConfigError` naming ``usage`` when unset."""
    from omegaconf import OmegaConf

    if key not in cfg or OmegaConf.is_missing(cfg, key) or cfg[key] in (None, ""):
        raise ConfigError(f"{key} is required: {usage}")
    return cfg[key]
