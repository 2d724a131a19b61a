import os
import subprocess
import sys
import time

from yoloz.host import UNDER_LOAD_SHARE, HostLoad, cpu_model

SPIN = "import time\nend = time.time() + {s}\nwhile time.time() < end: pass"


def test_cpu_time_of_other_processes_is_load_and_own_time_is_not():
    busy = [
        subprocess.Popen([sys.executable, "-c", SPIN.format(s=1.0)])
        for _ in range(os.cpu_count() or 1)
    ]
    time.sleep(0.2)  # the children are spinning
    with HostLoad() as load:
        time.sleep(0.6)
    for child in busy:
        child.wait()
    assert load.other_share is not None and load.other_share > 2 * UNDER_LOAD_SHARE
    assert load.under_load
    record = load.describe(threads=2)
    assert record["under_load"] is True and record["threads"] == 2
    assert record["cpu_model"] == cpu_model() and record["cpu_count"] == os.cpu_count()


def test_the_record_without_a_measurement_is_not_under_load():
    load = HostLoad()
    assert not load.under_load and load.describe(1)["host_other_share"] is None
