"""Lightning callbacks: size-binned mAP (test table, plots), batch-1 latency, auto-anchor."""

from yoloz.callbacks.autoanchor import AutoAnchor
from yoloz.callbacks.latency import LatencyCallback, format_latency
from yoloz.callbacks.map_callback import SizeBinnedMAPCallback, format_results_table
from yoloz.callbacks.plots import (
    plot_confusion_matrix,
    plot_map_by_size,
    plot_pr_curves,
    save_test_plots,
)

__all__ = [
    "AutoAnchor",
    "LatencyCallback",
    "SizeBinnedMAPCallback",
    "format_latency",
    "format_results_table",
    "plot_confusion_matrix",
    "plot_map_by_size",
    "plot_pr_curves",
    "save_test_plots",
]
