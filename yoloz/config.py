"""The one place that knows Hydra: the config module, resolvers, composition and option files.

Every other part of yoloz asks this module: the model builder composes presets with
:func:`compose`, the data module reads the packaged ``hyp`` defaults with :func:`read_option`,
the commands run through :func:`run_hydra` and tools list a group with :func:`config_options`.

The config tree ``conf/`` is installed as the package ``yoloz.conf`` (see pyproject.toml), so the
same code finds it in editable and regular installs.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator, Sequence
from importlib import resources
from typing import Any

import yaml

#: The package holding the config tree, and the same as a Hydra search path.
CONFIG_MODULE = "yoloz.conf"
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


def register_resolvers() -> None:
    """Registers yoloz's OmegaConf resolvers (idempotent).

    :func:`compose` and :func:`run_hydra` call it; nothing else needs to.
    ``${yoloz.on_gpu:A,B}`` is ``A`` when a CUDA device is present, else ``B``; configs use it for
    values that follow the machine (loader workers, precision, cuDNN benchmark), never in a
    defaults list: choices of config files are made by the commands, which print them.
    """
    from omegaconf import OmegaConf

    name = f"{RESOLVER_NAMESPACE}.on_gpu"
    if not OmegaConf.has_resolver(name):
        OmegaConf.register_new_resolver(name, _on_gpu)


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

    Works inside a running Hydra application too (its state is restored afterwards).

    Args:
        name: Config name relative to ``conf/`` (``"train"``, ``"test"``, ``"model/yolov5_s"``).
        overrides: Hydra overrides, as on a command line.

    Returns:
        The composed ``DictConfig``.
    """
    from hydra import compose as hydra_compose

    register_resolvers()
    with _config_module():
        return hydra_compose(config_name=name, overrides=list(overrides))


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
    text = resources.files(CONFIG_MODULE).joinpath(*group.split("/"), f"{option}.yaml").read_text()
    return yaml.safe_load(text) or {}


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

    Hydra's command line works as usual: ``--multirun``, ``--cfg job``, sweeps, launchers.

    Args:
        name: The primary config (``"train"``, ``"test"``, ``"detect"``).
        task: The task function; it receives the composed config of each job.
        arguments: The command line after the program name (default ``sys.argv[1:]``), already
            normalised by the command.
    """
    import hydra

    register_resolvers()
    main = hydra.main(version_base=VERSION_BASE, config_path=CONFIG_PATH, config_name=name)(task)
    with _command_line(sys.argv[1:] if arguments is None else arguments):
        main()


def required(cfg: Any, key: str, usage: str) -> Any:
    """Returns ``cfg[key]``, or raises a one-line `ConfigError` naming ``usage`` when unset."""
    from omegaconf import OmegaConf

    from yoloz.errors import ConfigError

    if key not in cfg or OmegaConf.is_missing(cfg, key) or cfg[key] in (None, ""):
        raise ConfigError(f"{key} is required: {usage}")
    return cfg[key]
