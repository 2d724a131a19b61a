"""``yoloz-report``: the study's tables and plots from many run folders.

Usage::

    yoloz-report runs/train/multirun/2026-01-01_10-00-00 --out reports/ablation
    yoloz-report reports/cpu_study/runs --out reports/cpu_study
    yoloz-report multirun/ runs/yoloz_s_640/results.json --out /tmp/report --label-key tags

Finds every ``results.json`` below the roots, names each run's variant and scale from its
resolved config, averages the seeds of each variant and scale, and writes ``results.csv``,
``summary.csv``, ``report.md``, ``ablation.md``, ``ablation.csv`` and the ``ablation_*.png``
plots into ``--out`` (see `yoloz.report.study`); prints ``report.md``. The same runs give
byte-identical files. A missing root, no results or a broken results file is a one-line
``error: <path>: <problem>`` and exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from yoloz.cli.common import report_errors


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parses the command line (``sys.argv[1:]`` when ``argv`` is None)."""
    parser = argparse.ArgumentParser(
        prog="yoloz-report",
        description="Study tables and plots from run folders holding results.json files.",
    )
    parser.add_argument(
        "roots", nargs="+", type=Path, help="run or multirun folders, or results.json files"
    )
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument(
        "--all-classes",
        action="store_true",
        help="ablation table and ratios over all classes instead of the class subset",
    )
    parser.add_argument(
        "--label-key", default=None, help="dotted config key naming the variant (e.g. tags)"
    )
    parser.add_argument(
        "--lr0",
        type=float,
        default=None,
        help="the protocol's lr0: runs at another lr0 are named lr×R (default: the baseline's "
        "most common lr0)",
    )
    parser.add_argument(
        "--skip-broken",
        action="store_true",
        help="skip unusable results files with a warning instead of failing",
    )
    return parser.parse_args(argv)


@report_errors
def main(argv: Sequence[str] | None = None) -> None:
    """Console entry point of ``yoloz-report``."""
    args = parse_args(argv)
    from yoloz.report import build_report  # after parsing: --help and usage errors answer at once

    report = build_report(
        args.roots,
        args.out,
        prefer_subset=not args.all_classes,
        label_key=args.label_key,
        skip_broken=args.skip_broken,
        lr0=args.lr0,
    )
    print(report.markdown, end="")
    print(f"wrote {len(report.files)} files to {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
