"""The freed heap goes back to the system after the cost volume (glibc keeps it otherwise)."""

import subprocess
import sys
import textwrap

import pytest

# A fresh process, so that the heap holds no holes from earlier tests: 1 MB blocks, each followed by a 4 KB one
# that stays, are freed; they stay resident (the heap cannot shrink from its top past the small ones) until the
# release.
SCENARIO = textwrap.dedent("""
    import numpy as np
    from depth_server.solver.heap import release_freed_memory

    def resident_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096 / 2**20

    np.ones(4 << 20, np.uint8)  # freed at once: glibc serves blocks up to 4 MB from its heap from now on
    start = resident_mb()
    blocks, pins = [], []
    for _ in range(160):
        blocks.append(np.ones(1 << 20, np.uint8))
        pins.append(np.ones(4096, np.uint8))  # from malloc: numpy caches its data below 1 KB
    del blocks
    freed = resident_mb()
    released = release_freed_memory()
    print(freed - start, resident_mb() - start, released)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's heap; reads /proc/self/statm")
def test_freed_heap_blocks_are_handed_back():
    out = subprocess.run([sys.executable, "-c", SCENARIO], capture_output=True, text=True, check=True).stdout.split()
    kept_mb, after_mb, released = float(out[0]), float(out[1]), out[2] == "True"
    assert released
    assert kept_mb > 150  # the 160 MB freed, still resident
    assert after_mb < 20  # handed back
