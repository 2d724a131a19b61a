"""The machine a timing ran on, and whether anything else was using it meanwhile.

A latency is only worth publishing beside the CPU model, the threads it used and the load of
the host while it was measured: the same tiny model takes 17 ms with the cores to itself and
hundreds of ms while another training shares them. `HostLoad` samples the busy time of every
core (``/proc/stat``) and the process's own CPU time around a measurement; what the cores
spent on other processes, as a share of the cores' time, is the load it was measured under.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Above this share of the machine's cores busy with other processes, a timing is "under load".
UNDER_LOAD_SHARE = 0.10


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what `platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def _busy_and_total_seconds() -> tuple[float, float] | None:
    """Busy and total CPU seconds of all cores since boot (Linux), else None."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    ticks = [int(v) for v in fields[:8]]
    idle = ticks[3] + ticks[4]  # idle + iowait
    per_second = os.sysconf("SC_CLK_TCK")
    return (sum(ticks) - idle) / per_second, sum(ticks) / per_second


@dataclass
class HostLoad:
    """The load of the host during a measurement: ``with HostLoad() as load: ...``.

    Attributes:
        other_share: Share of all cores' time spent on other processes (0..1), None where
            ``/proc/stat`` is missing.
        load_average: The 1-minute load average at the end (None where unavailable).
    """

    other_share: float | None = None
    load_average: float | None = None

    def __enter__(self) -> HostLoad:
        self._start = _busy_and_total_seconds()
        self._own = time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        end = _busy_and_total_seconds()
        own = time.process_time() - self._own
        if self._start is not None and end is not None and end[1] > self._start[1]:
            busy = end[0] - self._start[0]
            self.other_share = min(1.0, max(0.0, (busy - own) / (end[1] - self._start[1])))
        try:
            self.load_average = os.getloadavg()[0]
        except OSError:
            self.load_average = None

    @property
    def under_load(self) -> bool:
        """Whether other processes used more than `UNDER_LOAD_SHARE` of the cores."""
        return self.other_share is not None and self.other_share > UNDER_LOAD_SHARE

    def describe(self, threads: int) -> dict[str, Any]:
        """The record stored with a timing: CPU model, cores, threads and the load."""
        return {
            "cpu_model": cpu_model(),
            "cpu_count": os.cpu_count(),
            "threads": int(threads),
            "host_other_share": None if self.other_share is None else round(self.other_share, 3),
            "load_average_1m": None if self.load_average is None else round(self.load_average, 2),
            "under_load": self.under_load,
        }
