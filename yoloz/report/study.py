"""Builds the whole study report from run folders: collect, name, aggregate, write.

Outputs in the report folder (all regenerated; the same runs give the same bytes):

====================== ======================================================================
``results.csv``        one row per run (`yoloz.report.table.RESULTS_COLUMNS`)
``summary.csv``        per variant and scale: n, mean and std of every numeric column
``report.md``          the headline, the gain against image size, then per setting (scale
                       and image size): mean ± std, Δ to the baseline with Welch's t,
                       verdicts; the pooled runs; the sweeps' failed jobs, if any
``ablation.md``        the study's table: figures and ratios to the baseline
``ablation.csv``       the same per variant and scale, with stds and run folders
``ablation_*.png``     bars, family, tradeoff and ratio plots (`yoloz.report.plots`)
``headline_curve.png`` the recipe's gain against image size (when trained at several)
====================== ======================================================================

Runs that trained the same thing are pooled under one name first (`yoloz.report.pooling`).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from yoloz.report import plots
from yoloz.report.collect import (
    RESULTS_FILE,
    ReportError,
    Run,
    find_failed_jobs,
    find_results,
    read_run,
)
from yoloz.report.pooling import pool_runs
from yoloz.report.table import (
    Row,
    ablation_csv,
    ablation_keys,
    ablation_markdown,
    aggregate,
    mixed_settings,
    report_markdown,
    results_csv,
    summary_csv,
)
from yoloz.report.variants import BASELINE, name_runs

RESULTS_CSV = "results.csv"
SUMMARY_CSV = "summary.csv"
REPORT_MD = "report.md"
ABLATION_MD = "ablation.md"
ABLATION_CSV = "ablation.csv"
BARS_PNG = "ablation_bars.png"
FAMILY_PNG = "ablation_family.png"
TRADEOFF_PNG = "ablation_tradeoff.png"
RATIOS_PNG = "ablation_ratios.png"
CURVE_PNG = "headline_curve.png"


@dataclass
class Report:
    """What :func:`build_report` read and wrote.

    Attributes:
        runs: Every run, named, sorted by results file path.
        rows: The aggregated rows (scale, baseline first, then by name).
        use_subset: Whether the ablation table and plots use the class-subset metrics.
        files: The written files, in writing order.
        markdown: The text of ``report.md``.
        failed: The failed sweep jobs found (`yoloz.report.collect.find_failed_jobs`).
        pooled: One note per variant pooled into another (`yoloz.report.pooling.pool_runs`).
    """

    runs: list[Run]
    rows: list[Row]
    use_subset: bool
    files: list[Path]
    markdown: str
    failed: list[dict[str, Any]] = field(default_factory=list)
    pooled: list[str] = field(default_factory=list)


def failed_jobs_markdown(failed: Sequence[dict[str, Any]]) -> str:
    """The "Failed jobs" section of ``report.md`` (empty text when none failed)."""
    if not failed:
        return ""

    def cell(value: Any) -> str:
        return str(value).replace("|", "\\|").replace("\n", " ")

    lines = [
        "## Failed jobs",
        "",
        f"{len(failed)} sweep job(s) failed and are not in the tables above.",
        "",
        "| job | overrides | status | error | folder |",
        "|---|---|---|---|---|",
    ]
    for entry in failed:
        overrides = " ".join(str(o) for o in entry.get("overrides") or [])
        values = (entry.get("job", ""), overrides, entry.get("status", ""))
        values += (entry.get("error", ""), entry.get("job_dir", ""))
        lines.append("| " + " | ".join(cell(v) for v in values) + " |")
    return "\n".join(lines) + "\n"


def collect_runs(
    roots: Sequence[Path],
    label_key: str | None = None,
    skip_broken: bool = False,
    lr0: float | None = None,
) -> list[Run]:
    """Reads and names every run below the roots (not pooled: see `pool_runs`).

    Args:
        roots: Run folders, multirun folders or results files.
        label_key: Dotted config key naming the variant instead of the derived name.
        skip_broken: Skip an unusable results file with a warning on stderr instead of failing.
        lr0: The reference lr0 runs at other rates are named against (`name_runs`).

    Raises:
        ReportError: For a missing root, an unusable results file (unless skipped) or when no
            results file is found.
    """
    runs = []
    for root, path in find_results(roots):
        try:
            runs.append(read_run(path, root))
        except ReportError as exc:
            if not skip_broken:
                raise
            print(f"warning: skipped {exc}", file=sys.stderr)
    if not runs:
        where = ", ".join(str(r) for r in roots)
        raise ReportError(f"{where}: no usable {RESULTS_FILE} found")
    return name_runs(runs, label_key=label_key, lr0=lr0)


def build_report(
    roots: Sequence[Path],
    out: Path,
    prefer_subset: bool = True,
    label_key: str | None = None,
    skip_broken: bool = False,
    lr0: float | None = None,
) -> Report:
    """Reads every run below ``roots`` and writes the tables, CSV files and plots into ``out``.

    Args:
        roots: Run folders, multirun folders or results files.
        out: Output folder (created).
        prefer_subset: Use the class-subset figures in the ablation table and its plots when
            every run has them (the study averages yellow and blue); mixed runs use all
            classes everywhere. ``results.csv``, ``summary.csv`` and ``report.md`` always give
            all-class figures with the subset mAP@0.5 as its own column.
        label_key: Dotted config key naming the variant instead of the derived name.
        skip_broken: Skip unusable results files with a warning instead of failing.
        lr0: The reference lr0 (`name_runs`); None: the most common one of the baseline runs.

    Returns:
        The runs, rows and written files.

    Raises:
        ReportError: See :func:`collect_runs`.
    """
    runs = collect_runs(roots, label_key=label_key, skip_broken=skip_broken, lr0=lr0)
    pooled: list[str] = []
    if label_key is None:
        runs, pooled = pool_runs(runs)
    rows = aggregate(runs)
    for warning in mixed_settings(rows):
        print(f"warning: {warning}", file=sys.stderr)
    use_subset = prefer_subset and all(run.has_subset for run in runs)
    note = "class subset" if use_subset else "all classes"
    keys = ablation_keys(use_subset)
    failed = find_failed_jobs(roots)
    markdown = report_markdown(rows, keys[:2], pooled)
    if failed:
        markdown = markdown.rstrip("\n") + "\n\n" + failed_jobs_markdown(failed)
    loaded = under_load_note(runs)
    if loaded:
        print(f"warning: {loaded}", file=sys.stderr)
        markdown = markdown.rstrip("\n") + "\n\n" + loaded + "\n"
    out.mkdir(parents=True, exist_ok=True)
    texts = {
        RESULTS_CSV: results_csv(runs),
        SUMMARY_CSV: summary_csv(rows),
        REPORT_MD: markdown,
        ABLATION_MD: (
            f"Ablation: {len(runs)} runs, metrics over {note}; latency is batch-1 inference; "
            f"ratios are to {BASELINE} at the same scale.\n\n{ablation_markdown(rows, use_subset)}"
            + (f"\n{loaded}\n" if loaded else "")
        ),
        ABLATION_CSV: ablation_csv(rows, use_subset),
    }
    files = []
    for name, text in texts.items():
        (out / name).write_text(text, encoding="utf-8")
        files.append(out / name)
    files.append(plots.plot_bars(rows, out / BARS_PNG, keys[:2], note))
    files.append(plots.plot_family(rows, out / FAMILY_PNG))
    files.append(plots.plot_tradeoff(rows, out / TRADEOFF_PNG, note, keys[1]))
    files.append(plots.plot_ratios(rows, out / RATIOS_PNG, keys))
    curve = plots.plot_curve(rows, out / CURVE_PNG)
    if curve is not None:
        files.append(curve)
    return Report(
        runs=runs,
        rows=rows,
        use_subset=use_subset,
        files=files,
        markdown=markdown,
        failed=failed,
        pooled=pooled,
    )


def under_load_note(runs: Sequence[Run]) -> str:
    """A line naming the runs whose latency was measured under load ("" when none was)."""
    loaded = sorted(run.name for run in runs if run.latency_under_load)
    if not loaded:
        return ""
    return (
        f"Latency measured under load (other processes used the cores) in {len(loaded)} of "
        f"{len(runs)} runs, not comparable: {', '.join(loaded)}."
    )
