"""The machine a study job trains on, and the kernels every job of the studies trains with.

Training repeats bit for bit on one instruction set, not across them (the convergence study's
``PROTOCOL.md``, amendment 2), so each job runs with `KERNELS` and its run folder keeps a
`HOST_FILE` with one `host_record` per start, which the reports show.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

#: The machine a job trained on, written into its run folder when it starts and kept.
HOST_FILE = "host.json"
#: Every job trains with torch's and oneDNN's AVX2 kernels (PROTOCOL.md, amendment 2), so a
#: run repeats bit for bit on any x86-64 CPU of the study, AVX-512 or not.
KERNELS = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}


def host_record() -> dict[str, object]:
    """The CPU a job trains on: model, cores, AVX-512 or not, and torch's kernel level.

    Training is bit-for-bit repeatable on one instruction set, not across them, so the report
    names each run's.
    """
    import torch

    from yoloz.host import cpu_model

    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        flags = []
    return {
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "avx512f": "avx512f" in flags,
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "job_kernels": dict(KERNELS),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }


def record_start(run_dir: Path) -> None:
    """Appends this machine's `host_record` to ``run_dir``'s `HOST_FILE`.

    One record per start: a resumed job may have changed machines.
    """
    host = run_dir / HOST_FILE
    starts = json.loads(host.read_text()) if host.is_file() else []
    host.write_text(json.dumps([*starts, host_record()], indent=2) + "\n")
