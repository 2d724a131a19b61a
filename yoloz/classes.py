"""The cone classes: their names and order, the study's subset and how other spellings match.

The study's dataset, FSOCO and the synthetic cones share the four classes in this order
(class ids 0..3). Everything that names them (the synthetic generator, the FSOCO converter, the
test task, the default class subset, the cone colours of `yoloz.viz`) imports them from here.
"""

from __future__ import annotations

import re

#: The cone classes in class-id order.
CONE_CLASSES: tuple[str, ...] = ("yellow", "blue", "orange", "large_orange")
#: The classes the study averages its metrics over (the ``*_subset`` metrics).
STUDY_SUBSET: tuple[str, ...] = ("yellow", "blue")
#: Other spellings of cone classes, after `normalise_class_name`'s lower-casing.
CONE_ALIASES: dict[str, str] = {"big_orange": "large_orange", "orange_large": "large_orange"}
#: FSOCO's Supervisely class titles and their class ids (``unknown_cone`` has none).
FSOCO_CLASSES: dict[str, int] = {f"{name}_cone": i for i, name in enumerate(CONE_CLASSES)}


def normalise_class_name(name: str) -> str:
    """Lower-cases, joins words with ``_`` and drops a trailing ``cone`` (``Blue-Cone`` -> blue)."""
    text = re.sub(r"[^a-z0-9]+", "_", str(name).lower()).strip("_")
    text = re.sub(r"_?cones?$", "", text) or text
    return CONE_ALIASES.get(text, text)
