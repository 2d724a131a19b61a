"""Pools the runs that trained the same thing under one variant name.

Variant names come from the model config (`yoloz.report.variants`), but two configs can train
the same model: the study's ``anchors: auto`` variant fits 3 anchors per level exactly as the
baseline's auto-anchor check does when it fires, YOLOv5 N with S's width is YOLOv5 S. Runs are
pooled by `yoloz.report.collect.Run.pool_key` (the training fingerprint with the anchors the
run trained with): every run of one key is reported under one name, so such a variant is never
reported as a finding of its own, and its seeds count towards the pooled row's σ.

A run that repeats another's training with the same seed (the same pool key and seed: on the
CPU training is deterministic, so its figures are the other's) is one sample, not two: it is
counted once (`drop_repeats`), so a repeated seed neither weighs twice in the mean nor narrows
the seed σ.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from collections.abc import Set as AbstractSet
from dataclasses import replace

from yoloz.report.collect import METRIC_KEYS, Run
from yoloz.report.variants import BASELINE, scale_order


def preferred_name(names: Sequence[tuple[str, str]]) -> tuple[str, str]:
    """The name a pool is reported under: the baseline, else the fewest changes, then by name.

    Args:
        names: ``(variant, scale)`` of the pool's runs.
    """

    def key(name: tuple[str, str]) -> tuple:
        variant, scale = name
        return (variant != BASELINE, len(variant.split("+")), scale_order(scale), variant, scale)

    return min(names, key=key)


def pool_runs(runs: Sequence[Run]) -> tuple[list[Run], list[str]]:
    """Renames runs that share a pool key to one variant and scale.

    Args:
        runs: Named runs (`yoloz.report.variants.name_runs`).

    Returns:
        The runs in the given order (renamed where pooled; a repeat of another run's training
        and seed left out, see `drop_repeats`) and one note per pool that joined different
        names, e.g. ``3a at N (study_anchors3-seed0) trained what yolov5 at N trained ...``,
        then one per repeat left out.
    """
    pools: dict[str, list[Run]] = {}
    for run in runs:
        if run.pool_key:
            pools.setdefault(run.pool_key, []).append(run)
    renamed: dict[int, tuple[str, str]] = {}
    notes = []
    for members in pools.values():
        names = sorted({(run.variant, run.scale) for run in members})
        if len(names) < 2:
            continue
        target = preferred_name(names)
        for run in members:
            renamed[id(run)] = target
        for name in names:
            if name == target:
                continue
            folders = ", ".join(sorted(r.name for r in members if (r.variant, r.scale) == name))
            notes.append(
                f"`{name[0]}` at {name[1].upper()} ({folders}) trained what `{target[0]}` at "
                f"{target[1].upper()} trained (the same training fingerprint, with the anchors "
                f"each run trained with): pooled into `{target[0]}`."
            )
    pooled = [
        replace(run, variant=renamed[id(run)][0], scale=renamed[id(run)][1])
        if id(run) in renamed
        else run
        for run in runs
    ]
    moved = {
        id(new)
        for new, old in zip(pooled, runs, strict=True)
        if (new.variant, new.scale) != (old.variant, old.scale)
    }
    kept, repeats = drop_repeats(pooled, moved)
    return kept, sorted(notes) + repeats


def drop_repeats(
    runs: Sequence[Run], renamed: AbstractSet[int] = frozenset()
) -> tuple[list[Run], list[str]]:
    """Counts a training repeated with the same seed once.

    Runs with the same pool key and seed trained the same thing from the same seed. The one
    kept is, by folder name, the first of those that carried the pool's name before pooling,
    else the first.

    Args:
        runs: Pooled runs.
        renamed: ``id()`` of the runs `pool_runs` renamed into another variant's name.

    Returns:
        The runs without repeats (in the given order) and one note per repeat left out.
    """
    groups: dict[tuple[str, float], list[Run]] = {}
    for run in runs:
        seed = run.values.get("seed", math.nan)
        if run.pool_key and not math.isnan(seed):
            groups.setdefault((run.pool_key, seed), []).append(run)
    dropped: set[int] = set()
    notes = []
    for (_, seed), members in groups.items():
        if len(members) < 2:
            continue
        ordered = sorted(members, key=lambda r: (id(r) in renamed, r.name))
        kept = ordered[0]
        for run in ordered[1:]:
            dropped.add(id(run))
            same = _same_figures(run, kept)
            notes.append(
                f"{run.name} repeats {kept.name} (the same training and seed {seed:g}; "
                f"{'the same figures' if same else 'other figures: not bit-reproducible'}): "
                f"counted once, as {kept.name}."
            )
    return [run for run in runs if id(run) not in dropped], sorted(notes)


def _same_figures(a: Run, b: Run) -> bool:
    """Whether two runs have the same accuracy figures (NaN, a figure neither has, equal)."""

    def same(x: float, y: float) -> bool:
        return x == y or (math.isnan(x) and math.isnan(y))

    return all(same(a.values[key], b.values[key]) for key in METRIC_KEYS)
