"""The cone classes: their names and order, the study's subset and how other spellings match.

The study's dataset, FSOCO and the synthetic cones share the four classes in this order
(class ids 0..3). Everything that names them (the synthetic generator, the FSOCO converter, the
test task, the default class subset, the cone colours of `yoloz.viz`) imports them from here.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from yoloz.errors import ConfigError

#: The cone classes in class-id order.
CONE_CLASSES: tuple[str, ...] = ("yellow", "blue", "orange", "large_orange")
#: The classes the study averages its metrics over (the ``*_subset`` metrics).
STUDY_SUBSET: tuple[str, ...] = ("yellow", "blue")
#: Other spellings of cone classes, after `normalise_class_name`'s lower-casing.
CONE_ALIASES: dict[str, str] = {"big_orange": "large_orange", "orange_large": "large_orange"}
#: FSOCO's Supervisely class titles and their class ids (``unknown_cone`` has none).
FSOCO_CLASSES: dict[str, int] = {f"{name}_cone": i for i, name in enumerate(CONE_CLASSES)}
#: The one class of a single-class run (``data.single_cls``) over cone classes, and over others.
SINGLE_CONE_CLASS = "cone"
SINGLE_CLASS = "object"


def normalise_class_name(name: str) -> str:
    """Lower-cases, joins words with ``_`` and drops a trailing ``cone`` (``Blue-Cone`` -> blue)."""
    text = re.sub(r"[^a-z0-9]+", "_", str(name).lower()).strip("_")
    text = re.sub(r"_?cones?$", "", text) or text
    return CONE_ALIASES.get(text, text)


def single_class_name(class_names: Sequence[str]) -> str:
    """The name of all classes trained as one (YOLOv5's ``--single-cls`` says ``item``).

    A dataset of one class keeps its name (as in YOLOv5); otherwise `SINGLE_CONE_CLASS`
    (``cone``) when every name is a cone class after `normalise_class_name` (FSOCO's, the
    synthetic cones'), else `SINGLE_CLASS` (``object``).
    """
    if len(class_names) == 1:
        return str(class_names[0])
    keys = {normalise_class_name(n) for n in class_names}
    return SINGLE_CONE_CLASS if keys and keys <= set(CONE_CLASSES) else SINGLE_CLASS


def default_class_subset(class_names: Sequence[str]) -> list[str] | None:
    """The study's class subset for a dataset: its yellow and blue classes, if it has both.

    The subset is `yoloz.classes.STUDY_SUBSET`; names match after
    `~yoloz.classes.normalise_class_name` (FSOCO's ``yellow_cone`` counts as yellow).

    Returns:
        The dataset's own spelling of the two names, or None when either is missing (a
        single-class dataset, ``data.single_cls``, has no subset).
    """
    by_key = {normalise_class_name(n): str(n) for n in class_names}
    if all(key in by_key for key in STUDY_SUBSET):
        return [by_key[key] for key in STUDY_SUBSET]
    return None


def resolve_class_subset(
    request: str | Sequence[str] | None, class_names: Sequence[str]
) -> list[str] | None:
    """Turns a ``class_subset`` config value into class names.

    Args:
        request: ``"auto"`` (see `default_class_subset`), None (no subset) or class names.
        class_names: The dataset's classes.

    Raises:
        ConfigError: If a requested name is not a class of the dataset.
    """
    if request is None or (isinstance(request, str) and request.lower() in ("", "none", "null")):
        return None
    if isinstance(request, str) and request.lower() == "auto":
        return default_class_subset(class_names)
    names = [request] if isinstance(request, str) else [str(n) for n in request]
    unknown = [n for n in names if n not in class_names]
    if unknown:
        hint = (
            "; a single-class model has no subset: class_subset=null"
            if len(class_names) == 1
            else ""
        )
        raise ConfigError(
            f"class_subset names {unknown} are not classes of the dataset ({list(class_names)})"
            + hint
        )
    return names or None
