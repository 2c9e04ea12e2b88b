"""Progress lines for long work: written at once, and never far apart.

A :class:`Heartbeat` passes each line on to ``write`` (the command's flushed ``print``) and,
while it runs, writes the work's current status whenever ``every`` seconds have gone by
without a line: a run whose output goes to a file shows it is alive, how far it is and what it
is doing, even inside a step that takes minutes (an evaluation, a fine-tune).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class Heartbeat:
    """``line(text)`` writes ``text``; inside ``with``, a background thread writes ``status()``
    after every ``every`` seconds without a line."""

    def __init__(self, write: Callable[[str], None], status: Callable[[], str], every: float = 15.0):
        self.write, self.status, self.every = write, status, every
        self.last = time.monotonic()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def line(self, text: str) -> None:
        with self._lock:
            self.write(text)
            self.last = time.monotonic()

    def _beat(self) -> None:
        while not self._stop.wait(max(self.last + self.every - time.monotonic(), 0.05)):
            if time.monotonic() - self.last >= self.every:
                self.line(self.status())

    def __enter__(self) -> Heartbeat:
        self._stop.clear()
        self._thread = threading.Thread(target=self._beat, name="cerlla-heartbeat", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
