"""Freed memory handed back to the system after the cost volume.

glibc keeps the pages of freed heap blocks, and after the first large buffer is freed it serves every block up to
32 MB from the heap (its mmap threshold adapts). The volume's tile-sized temporaries and the spectra its scorers
share (:class:`~depth_server.solver.scorer.KernelMemo`) are such blocks: at 2808×1872 they left 0.3–0.9 GB resident
that nothing held, and the polish's large buffers, mapped apart, could not reuse it, so the solve's peak came on top
of it. ``malloc_trim(0)`` returns those pages. A fixed mmap threshold would too, but it took 20 % longer at 640×480
(each buffer mapped and faulted in afresh).
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable


def _malloc_trim() -> Callable[[int], int] | None:
    try:
        return ctypes.CDLL(None).malloc_trim  # glibc's; musl's and macOS's C libraries have none
    except (AttributeError, OSError):
        return None


_TRIM = _malloc_trim()


def release_freed_memory() -> bool:
    """Return the C heap's free pages to the system (glibc's ``malloc_trim``); False where the C library has none."""
    if _TRIM is None:
        return False
    _TRIM(0)
    return True
