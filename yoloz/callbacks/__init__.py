"""Lightning callbacks: size-binned mAP, latency, auto-anchor, per-epoch results, progress.

Also the interrupt checkpoint and the CSV logger that keeps ``metrics.csv`` across resumes.
"""

from yoloz.callbacks.autoanchor import AutoAnchor
from yoloz.callbacks.checkpoint import RunCheckpoint
from yoloz.callbacks.csv_history import CSVHistory, CSVLogger
from yoloz.callbacks.interrupt import InterruptCheckpoint
from yoloz.callbacks.latency import LatencyCallback, format_latency
from yoloz.callbacks.map_callback import SizeBinnedMAPCallback, format_results_table
from yoloz.callbacks.plots import (
    plot_confidence_curve,
    plot_confusion_matrix,
    plot_map_by_size,
    plot_pr_curves,
    save_test_plots,
)
from yoloz.callbacks.progress import EpochProgressBar
from yoloz.callbacks.results import ResultsCallback, plot_results, read_results
from yoloz.callbacks.run_plots import LabelsPlot, TestBatchPlot, TrainBatchPlot, batch_mosaic
from yoloz.callbacks.summary import DetectorSummary
from yoloz.callbacks.test_outputs import TestOutputsCallback

__all__ = [
    "AutoAnchor",
    "CSVHistory",
    "CSVLogger",
    "DetectorSummary",
    "EpochProgressBar",
    "InterruptCheckpoint",
    "LabelsPlot",
    "LatencyCallback",
    "TestOutputsCallback",
    "ResultsCallback",
    "RunCheckpoint",
    "SizeBinnedMAPCallback",
    "TestBatchPlot",
    "TrainBatchPlot",
    "batch_mosaic",
    "format_latency",
    "format_results_table",
    "plot_confusion_matrix",
    "plot_map_by_size",
    "plot_confidence_curve",
    "plot_pr_curves",
    "plot_results",
    "read_results",
    "save_test_plots",
]
