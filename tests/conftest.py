import atexit
import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator

import torch

# Without a GPU the Triton kernels run on CPU tensors under the interpreter, chosen when they are defined; with
# one, the tests run the compiled kernels on it.
if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")
# Run by pytest-xdist's workers (`make test` runs two), each worker computes on one core: torch's default of a
# thread a core in each worker oversubscribes the cores (a solve test took 7× its time alone). The servers and
# Ray workers the tests start inherit it.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
# python-gphoto2 picks libgphoto2's virtual USB camera when this is set before its import; the gphoto2
# backend tests put the files it serves there (tests/agent/test_gphoto.py).
if "VCAMERADIR" not in os.environ:
    os.environ["VCAMERADIR"] = tempfile.mkdtemp(prefix="vcamera-")
    atexit.register(shutil.rmtree, os.environ["VCAMERADIR"], True)

import numpy as np
import pytest

from defocus_common.lens import PAPER_LENS, ThinLens


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests of an xdist group first: the Ray tests, a third of the suite's time, run on one worker in a row,
    and the other worker takes the rest meanwhile (sent last, they could run alone at the end)."""
    items.sort(key=lambda item: item.get_closest_marker("xdist_group") is None)


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)


@pytest.fixture(scope="session")
def scene_dir(tmp_path_factory):
    """A small scene directory (48×64, a slanted plane 1.6–2.4 m, AIF + f/8) for service tests."""
    from tests.support.scenes import slanted_plane, texture, write_test_scene

    root = tmp_path_factory.mktemp("scene")
    return write_test_scene(root / "scene", texture(48, 64), slanted_plane(48, 64, 1.6, 2.4), f_numbers=(8.0,))


def depth_for_coc(coc_px: np.ndarray, lens: ThinLens = PAPER_LENS, side: str = "near") -> np.ndarray:
    """Depths (m) at which ``lens`` has the given CoC diameters, on the near or far side of focus."""
    k = lens.coc_scale_px
    focus = lens.focus_distance_m
    if side == "near":
        return focus / (1.0 + coc_px / k)
    assert np.all(coc_px < k), "the far side cannot reach this CoC"
    return focus / (1.0 - coc_px / k)


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Run the block with ``count`` torch threads. A Ray actor that asks for one CPU runs torch on one thread
    (Ray sets its OMP_NUM_THREADS): an offline reference computed on as many threads sums in the same order, so
    the two agree to rounding (the thread count alone moves a 4-iteration Marigold solve by ~1e-4)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def wait_until(condition, timeout_s: float, what: str) -> None:
    """Poll ``condition`` every 50 ms; AssertionError naming ``what`` when ``timeout_s`` passes first."""
    import time

    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def wait_progressing(condition, progress, stall_s: float, what: str) -> None:
    """Poll ``condition`` every 50 ms for as long as ``progress()`` (any comparable value: job states, iterations)
    keeps changing; AssertionError naming ``what`` once it has not changed for ``stall_s``. A machine busy with
    other work makes the wait longer, not red; a job that stopped moving still fails."""
    import time

    seen, since = progress(), time.monotonic()
    while not condition():
        now = progress()
        if now != seen:
            seen, since = now, time.monotonic()
        elif time.monotonic() - since > stall_s:
            raise AssertionError(f"timed out waiting for {what}: no progress in {stall_s:.0f} s (at {seen!r})")
        time.sleep(0.05)


def headway(queue, *jobs: str):
    """For :func:`wait_progressing`: what changes while a JobQueue's jobs move (state, attempts, iteration)."""
    return lambda: [(queue._jobs[j].state, queue._jobs[j].attempts, queue._jobs[j].iteration) for j in jobs]
