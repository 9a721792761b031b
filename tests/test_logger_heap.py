"""The logger's heap release: freed C-heap pages go back to the OS."""

import sys
from pathlib import Path

import pytest

from services.logger.heap import release_free_heap


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc and /proc: Linux only")
def test_freed_heap_pages_are_returned():
    # 96 MiB in 64 KiB blocks (below glibc's mmap threshold: they come from the heap), all freed but
    # the last, which pins the heap's top so that free() alone cannot shrink it
    blocks = [bytearray(64 * 1024) for _ in range(1536)]
    for b in blocks:
        b[::4096] = b"\1" * len(b[::4096])  # touch every page
    pin = blocks[-1]
    del blocks
    before = rss_mib()
    took = release_free_heap()
    after = rss_mib()
    assert took is not None and took < 1.0
    assert before - after > 48, (before, after)
    assert pin[0] == 1
