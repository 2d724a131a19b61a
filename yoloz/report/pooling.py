"""Pools the runs that trained the same thing under one variant name.

Variant names come from the model config (`yoloz.report.variants`), but two configs can train
the same model: the study's ``anchors: auto`` variant fits 3 anchors per level exactly as the
baseline's auto-anchor check does when it fires, YOLOv5 N with S's width is YOLOv5 S. Runs are
pooled by `yoloz.report.collect.Run.pool_key` (the training fingerprint with the anchors the
run trained with): every run of one key is reported under one name, so such a variant is never
reported as a finding of its own, and its seeds count towards the pooled row's σ.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

from yoloz.report.collect import Run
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
        The runs in the given order (renamed where pooled) and one note per pool that joined
        different names, e.g. ``3a at N (study_anchors3-seed0) trained what yolov5 at N
        trained ...``.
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
    return pooled, sorted(notes)
