"""The command's resources: handing freed heap back to the OS (glibc)."""

from __future__ import annotations

import platform
from pathlib import Path

import numpy as np
import pytest

from hierface.cluster.budget import release_free_heap


def _rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(platform.system() != "Linux" or not platform.libc_ver()[0] == "glibc", reason="glibc only")
def test_freed_heap_between_live_arrays_goes_back_to_the_os():
    """Arrays below the allocator's mmap threshold live in the heap: freeing most of them, with every eighth
    kept, leaves their pages resident (glibc keeps them for reuse) until the heap is trimmed."""
    blocks = [np.ones(100_000 // 8) for _ in range(2400)]  # 100 KB each, 240 MB, touched
    kept = blocks[::8]
    del blocks
    before = _rss_mib()
    assert release_free_heap() is True
    after = _rss_mib()
    assert before - after > 100, f"RSS {before:.0f} -> {after:.0f} MiB"
    assert all(float(k[0]) == 1.0 for k in kept)  # what is in use is untouched
