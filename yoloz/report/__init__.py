"""The study report: collect run folders, name variants, aggregate seeds, write tables and plots.

``yoloz-report ROOTS... --out DIR`` (`yoloz.cli.report`) is the command over this package:

- `yoloz.report.collect`: find ``results.json`` files and read each run's figures;
- `yoloz.report.variants`: name each run's scale and variant from its resolved config;
- `yoloz.report.table`: aggregate per variant and scale; CSV and markdown tables;
- `yoloz.report.plots`: the PNG plots;
- `yoloz.report.study`: `build_report`, all of the above into one folder.
"""

from yoloz.report.collect import ReportError, Run, find_results, read_run
from yoloz.report.study import Report, build_report, collect_runs
from yoloz.report.table import Row, aggregate
from yoloz.report.variants import BASELINE, name_runs, scale_of, variant_of

__all__ = [
    "BASELINE",
    "Report",
    "ReportError",
    "Row",
    "Run",
    "aggregate",
    "build_report",
    "collect_runs",
    "find_results",
    "name_runs",
    "read_run",
    "scale_of",
    "variant_of",
]
