"""Names each run's variant and scale from its resolved config (never from folder names).

The baseline, ``yolov5``, is CSPDarknet + PANet on P3-P5 with YOLOv5's default 3 anchors per
level, at a standard scale's depth and width multiples. Every difference from it is named,
joined by ``+`` in this order:

- the backbone and the neck, by their registry names (``densenet``, ``bifpn``);
- the levels: ``xs_incl`` (P2-P5), ``xs_excl`` (P2-P4 without P5, the paper's layout and the
  presets': ``unused_levels: drop``), ``xs_excl_keepP5`` (P2-P4 with P5 computed for the neck),
  else ``P`` + the levels (``P234``), with ``_drop`` when the maps above them are dropped;
- the anchors: ``Na`` for N anchors per level other than 3 (always fitted to the data);
  ``3a`` for ``anchors: auto`` with 3 anchors per level on the P3-P5 layout (3 anchors fitted
  to the data instead of YOLOv5's defaults); ``custom_anchors`` for an explicit anchor list.
  On other layouts ``default`` anchors are placeholders fitted to the data anyway (see
  `yoloz.module.YoloZModule.anchor_mode`), so ``auto`` is not named there;
- ``deep`` / ``wide``: the next scale's depth / width multiple (see :func:`scale_of`);
- ``lr×R``: the run's ``hyp.lr0`` is R times the reference lr0 of its scale: the one given
  (``yoloz-report --lr0``, a study's protocol lr0), else the most common lr0 among the runs
  at that scale whose components are the baseline's (see :func:`name_runs`).

A run of a preset family other than the baseline (``yoloz_m`` -> ``yoloz``) whose components
(anchor mode included) equal its preset's is named by the family, plus deep/wide and lr.
"""

from __future__ import annotations

import functools
import math
import re
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

from yoloz.errors import YolozError
from yoloz.models.builder import scales
from yoloz.models.levels import MAX_LEVEL
from yoloz.report.collect import Run

# (depth, width) multiples of the standard scales, in scale order, from conf/scale/
# (`yoloz.models.builder.scales`).
SCALES: dict[str, tuple[float, float]] = {
    scale.name: (scale.depth_multiple, scale.width_multiple) for scale in scales()
}
# "deep"/"wide" use the next scale's multiple; past x the study extends the series.
NEXT_MULTIPLES: dict[str, tuple[float, float]] = {
    scale.name: (scale.next_depth_multiple, scale.next_width_multiple) for scale in scales()
}
BASELINE = "yolov5"
BASELINE_LEVELS = (3, 4, 5)
BASELINE_ANCHORS = 3
LEVEL_NAMES = {
    ((2, 3, 4, 5), "keep"): "xs_incl",
    ((2, 3, 4), "drop"): "xs_excl",
    ((2, 3, 4), "keep"): "xs_excl_keepP5",
}
PRESET_NAME = re.compile(r"^(?P<family>[A-Za-z0-9]+)_(?P<scale>[nsmlx])$")
UNKNOWN_SCALE = "?"


@dataclass(frozen=True)
class Signature:
    """The ablated components of a model config.

    Attributes:
        backbone: Backbone registry name.
        neck: Neck registry name.
        levels: Detection levels.
        anchors: Anchors per level.
        anchor_mode: ``"default"`` (YOLOv5's anchors), ``"auto"`` (fitted to the data) or
            ``"list"`` (explicit anchors), as training treats the config's ``anchors``.
        unused_levels: ``"drop"`` when the maps above the highest detection level are not
            computed, else ``"keep"`` (also when the levels reach P5: nothing is above).
    """

    backbone: str | None
    neck: str | None
    levels: tuple[int, ...]
    anchors: int
    anchor_mode: str
    unused_levels: str = "keep"


BASELINE_SIGNATURE = Signature("cspdarknet", "pan", BASELINE_LEVELS, BASELINE_ANCHORS, "default")


def scale_order(scale: str) -> int:
    """Sort key of a scale letter: n, s, m, l, x, then anything else."""
    return list(SCALES).index(scale) if scale in SCALES else len(SCALES)


def _close(a: float, b: float) -> bool:
    return abs(float(a) - float(b)) < 5e-3


def scale_of(model_cfg: Mapping[str, Any]) -> tuple[str, list[str]]:
    """Names the scale of a model config and its deep/wide modifiers.

    The ``_<scale>`` suffix of the preset name wins; without one the scale is the one whose
    multiples match, or whose width (depth) matches with the next scale's depth (width). At N,
    the next depth is N's own (N and S share 0.33), so a "deep" N model is the baseline.

    Returns:
        ``(scale, modifiers)`` with modifiers a subset of ``["deep", "wide"]`` in that order;
        for multiples that match no standard scale the modifiers are ``d<depth>``,
        ``w<width>`` and the scale is the preset's suffix or ``"?"``.
    """
    depth = float(model_cfg.get("depth_multiple", math.nan))
    width = float(model_cfg.get("width_multiple", math.nan))
    match = PRESET_NAME.match(str(model_cfg.get("name", "")))
    candidates = [match["scale"]] if match else list(SCALES)
    exact = [s for s in candidates if _close(depth, SCALES[s][0]) and _close(width, SCALES[s][1])]
    for scale in exact + candidates:
        base_d, base_w = SCALES[scale]
        next_d, next_w = NEXT_MULTIPLES[scale]
        depth_mod = "" if _close(depth, base_d) else "deep" if _close(depth, next_d) else None
        width_mod = "" if _close(width, base_w) else "wide" if _close(width, next_w) else None
        if depth_mod is None or width_mod is None:
            continue
        return scale, [m for m in (depth_mod, width_mod) if m]
    return (match["scale"] if match else UNKNOWN_SCALE), [f"d{depth:g}", f"w{width:g}"]


def _component_name(node: Any) -> str | None:
    return node.get("name") if isinstance(node, Mapping) else node


def anchor_mode(model_cfg: Mapping[str, Any]) -> str:
    """How training treats the config's anchors: ``"default"``, ``"auto"`` or ``"list"``.

    ``default`` on a layout other than P3-P5 with 3 anchors is a placeholder set fitted to the
    data, i.e. ``"auto"``.
    """
    spec = model_cfg.get("anchors", "default")
    if isinstance(spec, list | tuple):
        return "list"
    levels = tuple(int(v) for v in model_cfg.get("levels", BASELINE_LEVELS))
    count = int(model_cfg.get("anchors_per_level", BASELINE_ANCHORS))
    standard = levels == BASELINE_LEVELS and count == BASELINE_ANCHORS
    return "auto" if spec == "auto" or not standard else str(spec)


def component_signature(model_cfg: Mapping[str, Any]) -> Signature:
    """Returns the ablated components of a model config."""
    levels = tuple(int(v) for v in model_cfg.get("levels", BASELINE_LEVELS))
    dropped = model_cfg.get("unused_levels", "keep") == "drop" and max(levels) < MAX_LEVEL
    return Signature(
        backbone=_component_name(model_cfg.get("backbone")),
        neck=_component_name(model_cfg.get("neck")),
        levels=levels,
        anchors=int(model_cfg.get("anchors_per_level", BASELINE_ANCHORS)),
        anchor_mode=anchor_mode(model_cfg),
        unused_levels="drop" if dropped else "keep",
    )


def describe_changes(signature: Signature) -> list[str]:
    """Names how a component signature differs from the baseline, in a fixed order."""
    base = BASELINE_SIGNATURE
    parts = [
        str(value)
        for value, reference in ((signature.backbone, base.backbone), (signature.neck, base.neck))
        if value != reference
    ]
    if signature.levels != base.levels:
        levels, unused = signature.levels, signature.unused_levels
        plain = "P" + "".join(str(v) for v in levels) + ("_drop" if unused == "drop" else "")
        parts.append(LEVEL_NAMES.get((levels, unused), plain))
    fitted_on_baseline_layout = signature.anchor_mode == "auto" and signature.levels == base.levels
    if signature.anchors != base.anchors or fitted_on_baseline_layout:
        parts.append(f"{signature.anchors}a")
    if signature.anchor_mode == "list":
        parts.append("custom_anchors")
    return parts


@functools.cache
def preset_signature(family: str, scale: str) -> Signature | None:
    """The component signature of the preset ``<family>_<scale>``; None when there is none."""
    from yoloz.models import model_config

    try:
        return component_signature(model_config(f"{family}_{scale}"))
    except YolozError:
        return None


def variant_of(model_cfg: Mapping[str, Any], scale: str, modifiers: Sequence[str]) -> str:
    """Names a model's variant from its components and deep/wide modifiers (no lr part)."""
    signature = component_signature(model_cfg)
    match = PRESET_NAME.match(str(model_cfg.get("name", "")))
    family = match["family"] if match else None
    preset = family and family != BASELINE and scale != UNKNOWN_SCALE
    if preset and preset_signature(family, scale) == signature:
        return "+".join([family, *modifiers])
    parts = describe_changes(signature) + list(modifiers)
    return "+".join(parts) if parts else BASELINE


def _lookup(tree: Mapping[str, Any], dotted: str) -> Any:
    node: Any = tree
    for key in dotted.split("."):
        if not isinstance(node, Mapping) or key not in node:
            return None
        node = node[key]
    return node


def reference_lr0(runs: Sequence[tuple[str, float | None]]) -> float | None:
    """The reference lr0 of one scale: the most common lr0 of its baseline-named runs.

    Ties go to the lr0 most common among all the scale's runs, then to the smallest. Without
    a baseline run the most common lr0 of all the scale's runs is the reference.

    Args:
        runs: ``(variant name without lr, lr0)`` of every run at the scale.
    """
    every = Counter(lr for _, lr in runs if lr is not None)
    base = Counter(lr for name, lr in runs if lr is not None and name == BASELINE)
    pool = base or every
    if not pool:
        return None
    return min(pool, key=lambda lr: (-pool[lr], -every[lr], lr))


def lr_part(lr0: float | None, reference: float | None) -> str | None:
    """``lr×<ratio>`` (ratio with ``:g``) when ``lr0`` differs from the reference, else None."""
    if lr0 is None or reference is None or reference <= 0:
        return None
    if math.isclose(lr0, reference, rel_tol=1e-6):
        return None
    return f"lr×{lr0 / reference:g}"


def name_runs(
    runs: Sequence[Run], label_key: str | None = None, lr0: float | None = None
) -> list[Run]:
    """Names every run's scale and variant (see the module docstring).

    The lr part needs the whole report: its reference is taken per scale over ``runs``.

    Args:
        runs: Runs as read by `yoloz.report.collect.read_run`.
        label_key: Dotted key of the resolved config whose value (a list is joined by ``+``)
            names the variant instead; runs without that key are named as usual.
        lr0: The reference lr0 of every scale (the protocol's); None: `reference_lr0` of the
            runs at each scale.

    Returns:
        The runs with ``variant`` and ``scale`` set, in the given order.
    """
    named: list[tuple[Run, str, bool]] = []
    for run in runs:
        scale, modifiers = scale_of(run.model)
        label = _lookup(run.config, label_key) if label_key else None
        if isinstance(label, list | tuple):
            label = "+".join(map(str, label))
        if label not in (None, ""):
            named.append((replace(run, scale=scale), str(label), True))
        else:
            named.append(
                (replace(run, scale=scale), variant_of(run.model, scale, modifiers), False)
            )
    by_scale: dict[str, list[tuple[str, float | None]]] = {}
    for run, name, labelled in named:
        if not labelled:
            by_scale.setdefault(run.scale, []).append((name, run.lr0))
    references = {
        scale: lr0 if lr0 is not None else reference_lr0(members)
        for scale, members in by_scale.items()
    }
    result = []
    for run, name, labelled in named:
        lr = None if labelled else lr_part(run.lr0, references.get(run.scale))
        if lr is not None:
            name = lr if name == BASELINE else f"{name}+{lr}"
        result.append(replace(run, variant=name))
    return result


#: The family whose preset at each scale is the paper's YOLO-Z recipe (conf/model/yoloz_*.yaml).
RECIPE_FAMILY = "yoloz"
#: Variant parts that are settings of a run, never components of a recipe.
NON_COMPONENT = re.compile(r"^(deep|wide|lr×.*|d[0-9.]+|w[0-9.]+)$")


def recipe_membership(variant: str, scale: str, family: str = RECIPE_FAMILY) -> str:
    """Whether a variant's changes are those the YOLO-Z recipe of its scale makes.

    The recipe is read from the ``<family>_<scale>`` preset's components, named as variants
    are (`describe_changes`), plus its anchor count when its anchors are fitted to the data: at
    S densenet, fpn, xs_excl and 3a; at X densenet, bifpn, xs_excl and 5a.

    Returns:
        ``"baseline"``, ``"recipe"`` (the preset itself), ``"yes"`` when every component the
        variant changes is one the recipe changes (the study chose it), ``"no"`` when one is
        not or the variant changes a setting (deep, wide, learning rate), ``"?"`` without a
        preset of that scale.
    """
    if variant == BASELINE:
        return "baseline"
    parts = variant.split("+")
    if parts[0] == family:
        return "recipe" if len(parts) == 1 else "no"
    signature = preset_signature(family, scale)
    if signature is None:
        return "?"
    recipe = set(describe_changes(signature))
    if signature.anchor_mode == "auto":  # anchors fitted to the data: "3a" on any layout
        recipe.add(f"{signature.anchors}a")
    if any(NON_COMPONENT.match(part) for part in parts):
        return "no"
    return "yes" if set(parts) <= recipe else "no"
