"""Progress a person can read: tqdm bars on a terminal; elsewhere (a log file, ``nohup``, a service) a plain
line per stage every few seconds once it has run that long, so a long run shows life and a short one
stays quiet. Text lines go through :meth:`Bars.say`, which
clears the bars first, so the two never collide.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

PLAIN_EVERY_S = 5.0
"""Seconds between plain progress lines when stderr is not a terminal."""


def _eta(done: float, total: float, elapsed_s: float) -> str:
    if done <= 0 or total <= done or elapsed_s <= 0:
        return ""
    left = elapsed_s * (total - done) / done
    return f", ETA {int(left // 60)}:{int(left % 60):02d}"


class Bars:
    """One progress bar (or plain line) per stage. ``bars(stage, done, total, note="")``.

    Args:
        stream: where bars and lines go (default stderr).
        every_s: seconds between plain lines per stage when ``stream`` is not a terminal.
    """

    def __init__(self, stream: TextIO | None = None, every_s: float = PLAIN_EVERY_S) -> None:
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = every_s
        self._bars: dict[str, Any] = {}
        self._plain: dict[str, tuple[float, float | None]] = {}  # stage → (started, last line printed)
        self._finished: set[str] = set()

    def start(self, stage: str) -> None:
        """(Re)start a stage's clock, e.g. when a queued job begins to run: its ETA excludes the wait."""
        self._plain.pop(stage, None)
        self._finished.discard(stage)
        bar = self._bars.pop(stage, None)
        if bar is not None:
            bar.close()

    def __call__(self, stage: str, done: float, total: float, note: str = "") -> None:
        if self.tty:
            self._tty(stage, done, total, note)
            return
        if stage in self._finished:
            return
        now = time.monotonic()
        started, last = self._plain.setdefault(stage, (now, None))
        # A stage over within every_s prints nothing; a longer one a line every every_s, and its last.
        if now - (started if last is None else last) >= self.every_s or (done >= total and last is not None):
            size = (lambda v: f"{v / 1e6:.1f} MB") if stage.startswith("upload") else (lambda v: f"{v:g}")
            extra = f", {note}" if note else ""
            self.stream.write(f"{stage}: {size(done)} of {size(total)}{extra}{_eta(done, total, now - started)}\n")
            self.stream.flush()
            self._plain[stage] = (started, now)
            if done >= total:
                self._finished.add(stage)

    def _tty(self, stage: str, done: float, total: float, note: str) -> None:
        bar = self._bars.get(stage)
        if bar is None:
            from tqdm import tqdm

            unit = {"unit": "B", "unit_scale": True} if stage.startswith("upload") else {}
            bar = self._bars[stage] = tqdm(total=total, desc=stage, file=self.stream, leave=False, **unit)
        bar.update(done - bar.n)
        if note:
            bar.set_postfix_str(note, refresh=False)

    def describe(self, stage: str, label: str) -> None:
        """Change a stage's label (``queued #2``) on a terminal; a plain line elsewhere."""
        if self.tty:
            bar = self._bars.get(stage)
            if bar is not None:
                bar.set_description(label)
                return
        self.say(f"{stage}: {label}")

    def say(self, line: str) -> None:
        """A text line that does not collide with the bars."""
        if self.tty and self._bars:
            from tqdm import tqdm

            tqdm.write(line, file=self.stream)
        else:
            self.stream.write(line + "\n")
            self.stream.flush()

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()
        self._bars.clear()
