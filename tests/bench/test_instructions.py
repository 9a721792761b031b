"""The instruction counter of the A/B tool: perf's per-thread output parsed, threads mapped to processes."""

import os
import threading

import pytest

from services.tools.bench import instructions as ins

PERF_OUTPUT = """# started on Mon Dec 21 04:57:11 2026

python-17193,200366925,,instructions:u,171261497,100.00,,
tx-0-17354,9190864,,instructions:u,83521121,100.00,,
python-17194,<not counted>,,instructions:u,0,100.00,,
acc-0-17355,<not supported>,,instructions:u,0,0.00,,
python-17193,5,,instructions:u,1,100.00,,
"""


def test_parse_per_thread_sums_per_tid_and_skips_uncounted_rows():
    assert ins.parse_per_thread(PERF_OUTPUT) == {17193: 200366930, 17354: 9190864}


def test_per_tick_by_role_averages_a_roles_processes():
    counts = {"encoder/0": 2_000_000, "encoder/1": 4_000_000, "sim": 10_000_000}
    assert ins.per_tick_by_role(counts, ticks=10) == {"encoder": 0.3, "sim": 1.0, "total": 1.6}


def test_threads_of_lists_this_process_threads():
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        tids = ins.threads_of(os.getpid())
        assert os.getpid() in tids and t.native_id in tids
    finally:
        stop.set()
        t.join()


@pytest.mark.skipif(bool(ins.available()), reason="perf cannot count instructions here")
def test_counter_counts_a_busy_process():
    import subprocess
    import sys
    import time
    p = subprocess.Popen([sys.executable, "-c", "import time\nwhile True:\n    sum(range(1000)); time.sleep(0.001)"])
    try:
        time.sleep(0.3)
        counter = ins.InstructionCounter({"busy": p.pid})
        counter.start()
        time.sleep(1.0)
        counts = counter.stop()
    finally:
        p.kill()
        p.wait()
    assert counts["busy"] > 1_000_000


def test_count_from_tick_zero_refuses_to_stop_before_it_started():
    with pytest.raises(RuntimeError, match="never reached tick 0"):
        ins.CountFromTickZero().stop()
