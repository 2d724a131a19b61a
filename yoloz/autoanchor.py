"""Anchors from data: k-means on box sizes, then genetic evolution of the anchor fitness.

The procedure follows YOLOv5's auto-anchor:

- A box and an anchor fit each other by ``min(r, 1/r)`` over the width and height ratios
  ``r``; a box's best fit is its largest over all anchors. A box is recallable when its best fit
  exceeds ``1 / anchor_t``: the best possible recall (BPR) is the share of recallable boxes,
  anchors-above-threshold (AAT) the mean number of anchors that fit a box above ``1 / anchor_t``.
- The fitness of a set of anchors is the mean best fit, counting only recallable boxes.
- Boxes with both sides under 2 pixels are left out; k-means runs on the sizes divided by their
  standard deviation (whitened) and the centres are scaled back. ``init="kmeans"`` (the
  default) is YOLOv5's start: SciPy's ``kmeans`` with 30 runs, the one of lowest distortion.
  ``init="fittest"`` also runs k-means on the whitened log sizes, tries several k-means++ starts
  in both spaces and seeds the evolution with the fittest solution: higher anchor fitness, but
  on small-box data its anchors crowd towards the many small boxes (the largest anchor at 256 px
  on the synthetic cones: 22x31 px against YOLOv5's 34x45), so it is an option.
- Evolution: 1,000 generations; each mutates every coordinate with probability 0.9 by a factor
  ``1 + g * s * N(0, 1)`` with ``s = 0.1`` and one uniform ``g`` per generation, clipped to
  ``[0.3, 3.0]``; anchors stay at least 2 pixels; a mutant replaces the parent when fitter.
- The result is sorted by area and split into levels, smallest anchors on the finest level.

All randomness comes from one seeded `numpy.random.Generator`, so a seed gives one answer.

Training runs the check at fit start through `yoloz.callbacks.AutoAnchor`; ``anchors.yaml`` is
written and read by `yoloz.checkpoint.write_anchors_yaml` / `read_anchors_yaml`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from yoloz.errors import ConfigError

#: BPR under which mode "check" recomputes the anchors.
BPR_THRESHOLD = 0.98
#: Boxes whose sides are all below this many pixels are left out of the fit.
MIN_BOX_SIZE = 2.0
#: Anchors are kept at least this many pixels wide and high during evolution.
MIN_ANCHOR_SIZE = 2.0
#: Evolution's mutation probability per coordinate, noise scale and factor range.
MUTATION_PROB = 0.9
MUTATION_SIGMA = 0.1
MUTATION_CLIP = (0.3, 3.0)
#: Boxes beyond this many are subsampled (seeded) for the fit; metrics always use all boxes.
MAX_FIT_BOXES = 50_000
#: Modes of `check_and_fit_anchors`.
MODES = ("check", "auto", "force", "off")
#: Starting points of the evolution (`initial_anchors`): YOLOv5's k-means, or the fittest start.
INITS = ("kmeans", "fittest")
#: Runs of YOLOv5's k-means start (SciPy's ``iter``; the lowest-distortion run is kept).
KMEANS_RUNS = 30
#: Values of the ``autoanchor`` setting (module hyperparameter, `yoloz.callbacks.AutoAnchor`).
SETTINGS = (True, False, "check", "force", "off")


def check_autoanchor(value: bool | str) -> bool | str:
    """Validates the ``autoanchor`` setting (True, False, "check", "force" or "off").

    Raises:
        ConfigError: For any other value.
    """
    if isinstance(value, bool) or value in ("check", "force", "off"):
        return value
    raise ConfigError(f"autoanchor must be true, false, 'check', 'force' or 'off', got {value!r}")


def check_anchor_init(value: str) -> str:
    """Validates an ``anchor_init`` setting (`INITS`)."""
    if value not in INITS:
        raise ConfigError(f"anchor_init must be one of {INITS}, got {value!r}")
    return str(value)


def _as_wh(wh: np.ndarray | torch.Tensor) -> np.ndarray:
    array = np.asarray(wh.detach().cpu() if isinstance(wh, torch.Tensor) else wh, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ValueError(f"box sizes must be [N, 2] (width, height), got {array.shape}")
    return array


def filter_small_boxes(wh: np.ndarray, min_size: float = MIN_BOX_SIZE) -> np.ndarray:
    """Drops boxes whose width and height are both below ``min_size`` pixels.

    Args:
        wh: Box sizes ``[N, 2]`` in pixels.
        min_size: Threshold in pixels.

    Returns:
        The kept sizes ``[M, 2]``.
    """
    wh = _as_wh(wh)
    return wh[(wh >= min_size).any(axis=1)]


def _fit_matrix(wh: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """Fit ``min(r, 1/r)`` of every box to every anchor, worst of width and height: ``[N, K]``."""
    ratio = wh[:, None, :] / anchors[None, :, :]
    return np.minimum(ratio, 1.0 / ratio).min(axis=2)


def anchor_metrics(
    wh: np.ndarray | torch.Tensor, anchors: np.ndarray | torch.Tensor, anchor_t: float = 4.0
) -> tuple[float, float]:
    """Best possible recall and anchors-above-threshold of anchors on boxes.

    Args:
        wh: Box sizes ``[N, 2]`` in pixels at the training image size.
        anchors: Anchors ``[..., 2]`` in pixels (any leading shape, e.g. ``[L, A, 2]``).
        anchor_t: Width/height ratio bound of the loss's assignment.

    Returns:
        ``(bpr, aat)``: share of boxes with some anchor within the ratio bound, and mean number
        of such anchors per box. Both are 0 when there are no boxes.
    """
    wh = _as_wh(wh)
    flat = _as_wh(np.asarray(_to_numpy(anchors)).reshape(-1, 2))
    if len(wh) == 0:
        return 0.0, 0.0
    fit = _fit_matrix(wh, flat)
    threshold = 1.0 / anchor_t
    bpr = float((fit.max(axis=1) > threshold).mean())
    aat = float((fit > threshold).sum(axis=1).mean())
    return bpr, aat


class _Fitness:
    """Anchor fitness on fixed boxes, computed in log space (float32) for speed.

    ``min(r, 1/r) = exp(-|log w - log a|)``, so the worst-side fit of a box to an anchor is
    ``exp(-max(|dlog w|, |dlog h|))`` and the best anchor is the one with the smallest such max.
    """

    def __init__(self, wh: np.ndarray, anchor_t: float) -> None:
        log_wh = np.log(wh).astype(np.float32)
        self.log_w, self.log_h = log_wh[:, 0:1].copy(), log_wh[:, 1:2].copy()
        self.log_t = np.float32(np.log(anchor_t))

    def __call__(self, anchors: np.ndarray) -> float:
        log_a = np.log(anchors).astype(np.float32)
        diff_w = np.abs(self.log_w - log_a[None, :, 0])
        diff_h = np.abs(self.log_h - log_a[None, :, 1])
        best = np.maximum(diff_w, diff_h, out=diff_w).min(axis=1)
        fit = np.exp(-best, dtype=np.float64)
        return float(np.where(best < self.log_t, fit, 0.0).mean())


def _kmeans_candidates(
    values: np.ndarray, num_anchors: int, rng: np.random.Generator, restarts: int
) -> list[np.ndarray]:
    """``restarts`` k-means++ solutions ``[K, 2]`` of ``values`` divided by their std."""
    from scipy.cluster.vq import ClusterError, kmeans2  # imported on first fit (0.3 s)

    scale = _safe_std(values)
    candidates = []
    for _ in range(restarts):
        try:
            centres, _ = kmeans2(
                values / scale, num_anchors, iter=30, minit="++", missing="raise", rng=rng
            )
        except ClusterError:  # a cluster lost all its points: skip this run
            continue
        candidates.append(centres * scale)
    return candidates


def yolov5_kmeans(wh: np.ndarray, num_anchors: int, rng: np.random.Generator) -> np.ndarray | None:
    """YOLOv5's start: k-means of the whitened sizes, lowest distortion of `KMEANS_RUNS` runs.

    Returns:
        Centres ``[K, 2]`` in pixels, or None when k-means finds fewer than ``K`` distinct ones.
    """
    from scipy.cluster.vq import kmeans

    scale = _safe_std(wh)
    centres, _ = kmeans(wh / scale, num_anchors, iter=KMEANS_RUNS, rng=rng)
    if len(centres) != num_anchors or not np.isfinite(centres).all():
        return None
    return centres * scale


def _safe_std(values: np.ndarray) -> np.ndarray:
    scale = values.std(axis=0)
    return np.where(scale > 0, scale, 1.0)


def initial_anchors(
    wh: np.ndarray,
    num_anchors: int,
    anchor_t: float,
    rng: np.random.Generator,
    restarts: int = 8,
    init: str = "kmeans",
) -> np.ndarray:
    """Starting anchors for evolution: YOLOv5's k-means, or the fittest of several solutions.

    ``init="kmeans"``: `yolov5_kmeans`. ``init="fittest"``: candidates are k-means++ runs on
    the sizes divided by their standard deviation (YOLOv5's whitened k-means) and on the log
    sizes divided by theirs. Distances between log sizes are
    size ratios, the quantity the fitness scores, so there small boxes are not swallowed by
    clusters of large ones; the candidate with the highest fitness wins. With fewer distinct
    boxes than anchors, boxes at evenly spaced area quantiles are used instead.

    Args:
        wh: Box sizes ``[N, 2]`` in pixels (already filtered).
        num_anchors: Number of anchors ``K``.
        anchor_t: Width/height ratio bound (for the fitness).
        rng: Random generator.
        restarts: k-means++ runs per space (``"fittest"``).
        init: ``"kmeans"`` or ``"fittest"`` (`INITS`).

    Returns:
        Anchors ``[K, 2]`` in pixels, sorted by area.
    """
    check_anchor_init(init)
    candidates = []
    enough_boxes = len(np.unique(wh, axis=0)) >= num_anchors
    if enough_boxes and init == "kmeans":
        centres = yolov5_kmeans(wh, num_anchors, rng)
        candidates = [] if centres is None else [centres.clip(min=MIN_ANCHOR_SIZE)]
    elif enough_boxes:
        pixel = _kmeans_candidates(wh, num_anchors, rng, restarts)
        log = [np.exp(c) for c in _kmeans_candidates(np.log(wh), num_anchors, rng, restarts)]
        candidates = [c.clip(min=MIN_ANCHOR_SIZE) for c in pixel + log if np.isfinite(c).all()]
    if not candidates:
        order = np.argsort(wh.prod(axis=1))
        picks = np.linspace(0, len(wh) - 1, num_anchors).round().astype(int)
        candidates = [wh[order[picks]].clip(min=MIN_ANCHOR_SIZE)]
    best = max(candidates, key=_Fitness(wh, anchor_t))
    return best[np.argsort(best.prod(axis=1))]


def evolve_anchors(
    wh: np.ndarray,
    anchors: np.ndarray,
    anchor_t: float = 4.0,
    generations: int = 1000,
    rng: np.random.Generator | None = None,
    progress: bool = True,
) -> tuple[np.ndarray, float]:
    """Improves anchors by mutation and selection of the fitness (see the module docstring).

    Args:
        wh: Box sizes ``[N, 2]`` in pixels (already filtered).
        anchors: Starting anchors ``[K, 2]`` in pixels.
        anchor_t: Width/height ratio bound.
        generations: Number of mutations tried.
        rng: Random generator (a fresh seed-0 generator when None).
        progress: Show a tqdm progress bar with the current fitness.

    Returns:
        ``(anchors [K, 2], fitness)`` of the fittest set found.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    fitness = _Fitness(wh, anchor_t)
    best = np.asarray(anchors, dtype=np.float64).copy()
    best_fit = fitness(best)
    bar = tqdm(range(generations), desc="Evolving anchors", disable=not progress, leave=False)
    for _ in bar:
        candidate = (best * _mutation(best.shape, rng)).clip(min=MIN_ANCHOR_SIZE)
        candidate_fit = fitness(candidate)
        if candidate_fit > best_fit:
            best, best_fit = candidate, candidate_fit
            bar.set_postfix(fitness=f"{best_fit:.4f}")
    bar.close()
    return best, best_fit


def _mutation(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Multiplicative noise that changes at least one coordinate."""
    while True:
        gain = rng.random()
        mask = rng.random(shape) < MUTATION_PROB
        factor = (mask * gain * rng.standard_normal(shape) * MUTATION_SIGMA + 1).clip(
            *MUTATION_CLIP
        )
        if (factor != 1).any():
            return factor


def sort_anchors(anchors: np.ndarray, num_levels: int) -> np.ndarray:
    """Sorts anchors by area and splits them into levels, smallest on the first (finest) level.

    Args:
        anchors: ``[K, 2]`` or ``[L, A, 2]`` anchors with ``K = L * A``.
        num_levels: Number of levels ``L``.

    Returns:
        ``[L, A, 2]`` anchors.
    """
    flat = np.asarray(anchors, dtype=np.float64).reshape(-1, 2)
    if len(flat) % num_levels:
        raise ValueError(f"{len(flat)} anchors cannot be split into {num_levels} levels")
    flat = flat[np.argsort(flat.prod(axis=1), kind="stable")]
    return flat.reshape(num_levels, -1, 2)


def kmean_anchors(
    wh: np.ndarray | torch.Tensor,
    num_levels: int,
    anchors_per_level: int,
    anchor_t: float = 4.0,
    generations: int = 1000,
    seed: int = 0,
    progress: bool = True,
    max_boxes: int | None = MAX_FIT_BOXES,
    init: str = "kmeans",
) -> np.ndarray:
    """Computes anchors for boxes: whitened k-means, then genetic evolution.

    Args:
        wh: Box sizes ``[N, 2]`` in pixels at the training image size.
        num_levels: Number of detection levels ``L``.
        anchors_per_level: Anchors per level ``A``.
        anchor_t: Width/height ratio bound of the loss's assignment.
        generations: Evolution generations (0 keeps the k-means result).
        seed: Seed of the random generator (k-means and evolution).
        progress: Show a progress bar during evolution.
        max_boxes: Fit on a seeded random subset of this many boxes when there are more (the
            fitness of 50,000 boxes has a standard error near 0.001); None uses all.
        init: Start of the evolution, ``"kmeans"`` (YOLOv5's) or ``"fittest"`` (`INITS`).

    Returns:
        Anchors ``[L, A, 2]`` in pixels, sorted by area, smallest on the finest level.

    Raises:
        ValueError: When no box has a side of at least 2 pixels.
    """
    boxes = filter_small_boxes(wh)
    if len(boxes) == 0:
        raise ValueError(
            f"no boxes of at least {MIN_BOX_SIZE:g} pixels to fit anchors to "
            f"({len(_as_wh(wh))} boxes given)"
        )
    num_anchors = num_levels * anchors_per_level
    rng = np.random.default_rng(seed)
    if max_boxes is not None and len(boxes) > max_boxes:
        boxes = boxes[np.sort(rng.choice(len(boxes), max_boxes, replace=False))]
    initial = initial_anchors(boxes, num_anchors, anchor_t, rng, init=init)
    evolved, _ = evolve_anchors(boxes, initial, anchor_t, generations, rng, progress)
    return sort_anchors(evolved, num_levels)


def _to_numpy(anchors: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(anchors, torch.Tensor):
        return anchors.detach().cpu().double().numpy()
    return np.asarray(anchors, dtype=np.float64)


def check_and_fit_anchors(
    wh: np.ndarray | torch.Tensor,
    anchors: np.ndarray | torch.Tensor,
    anchor_t: float = 4.0,
    mode: str = "check",
    generations: int = 1000,
    seed: int = 0,
    bpr_threshold: float = BPR_THRESHOLD,
    progress: bool = True,
    max_boxes: int | None = MAX_FIT_BOXES,
    init: str = "kmeans",
) -> tuple[np.ndarray | torch.Tensor, dict[str, Any]]:
    """Decides the anchors to train with.

    Modes:
        ``"check"``: keep ``anchors`` when their BPR reaches ``bpr_threshold``; otherwise compute
            new ones and take them only if their BPR is higher (YOLOv5's check).
        ``"auto"``: ``anchors`` are placeholders; always compute and take new ones.
        ``"force"``: always compute and take new ones.
        ``"off"``: keep ``anchors``; only measure them.

    With no usable box (all under 2 pixels, or none), the given anchors are kept and the report
    says why.

    Args:
        wh: Training box sizes ``[N, 2]`` in pixels at the training image size.
        anchors: Current anchors ``[L, A, 2]`` in pixels (numpy array or tensor).
        anchor_t: Width/height ratio bound of the loss's assignment.
        mode: One of ``"check"``, ``"auto"``, ``"force"``, ``"off"``.
        generations: Evolution generations.
        seed: Seed of the fit.
        bpr_threshold: BPR under which ``"check"`` recomputes.
        progress: Show a progress bar during evolution.
        max_boxes: Box subsample size of the fit (see `kmean_anchors`).
        init: Start of the evolution (see `kmean_anchors`).

    Returns:
        ``(anchors, report)``: anchors ``[L, A, 2]`` of the same kind as given (a tensor keeps
        its dtype and device), and a JSON-friendly dict with ``mode``, ``num_boxes``,
        ``anchor_t``, ``bpr_before``, ``aat_before``, ``bpr_after``, ``aat_after``,
        ``recomputed``, ``replaced`` and a one-line ``message``.
    """
    if mode not in MODES:
        raise ConfigError(f"auto-anchor mode must be one of {MODES}, got {mode!r}")
    current = _to_numpy(anchors)
    if current.ndim != 3 or current.shape[-1] != 2:
        raise ValueError(f"anchors must be [levels, anchors, 2], got {current.shape}")
    boxes = _as_wh(wh)
    bpr, aat = anchor_metrics(boxes, current, anchor_t)
    report: dict[str, Any] = {
        "mode": mode,
        "num_boxes": len(boxes),
        "anchor_t": float(anchor_t),
        "bpr_before": bpr,
        "aat_before": aat,
        "bpr_after": bpr,
        "aat_after": aat,
        "recomputed": False,
        "replaced": False,
    }
    if mode == "off":
        report["message"] = f"anchors kept (auto-anchor off), BPR {bpr:.4f}"
        return anchors, report
    if len(filter_small_boxes(boxes)) == 0:
        report["message"] = "anchors kept: no training box of at least 2 pixels to fit"
        return anchors, report
    if mode == "check" and bpr >= bpr_threshold:
        report["message"] = f"anchors kept: BPR {bpr:.4f} >= {bpr_threshold}"
        return anchors, report

    num_levels, per_level = current.shape[:2]
    fitted = kmean_anchors(
        boxes, num_levels, per_level, anchor_t, generations, seed, progress, max_boxes, init
    )
    new_bpr, new_aat = anchor_metrics(boxes, fitted, anchor_t)
    report["recomputed"] = True
    if mode == "check" and new_bpr <= bpr:
        report["message"] = f"anchors kept: recomputed BPR {new_bpr:.4f} is not above {bpr:.4f}"
        return anchors, report
    report.update(bpr_after=new_bpr, aat_after=new_aat, replaced=True)
    report["message"] = f"anchors replaced: BPR {bpr:.4f} -> {new_bpr:.4f}"
    if isinstance(anchors, torch.Tensor):
        return torch.as_tensor(fitted, dtype=anchors.dtype, device=anchors.device), report
    return fitted, report
