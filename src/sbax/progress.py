"""A one-line progress display for the command line: ``loading scene.txt  2.4 s``, then
``solving  iteration 12/50  cost 1.334e+04  18.0 s``, then ``writing out.txt``.

The line lives on a terminal (stderr by default) and is redrawn in place by a small
background thread, so that it shows the elapsed time while a long phase (a parse, a
factorisation) gives no news. When the stream is not a terminal nothing is drawn at all.
The solver itself never prints: the display learns about iterations through the loop's
callback mechanism (:meth:`Progress.iteration_callback`). Lines the command prints while the
display is up (the iteration table) go through :meth:`Progress.print`, which clears the status
line first and draws it again after.

>>> import io
>>> with Progress(stream=io.StringIO()) as progress:   # not a terminal: silent
...     with progress.phase("loading scene.txt"):
...         pass
"""

from __future__ import annotations

import sys
import threading
import time
from contextlib import contextmanager
from typing import TextIO


class Progress:
    """The status line; see the module docstring. ``enabled=None`` means "when ``stream`` is a terminal"."""

    def __init__(self, stream: TextIO | None = None, *, enabled: bool | None = None, interval_s: float = 0.2,
                 max_num_iterations: int | None = None):
        self.stream = stream if stream is not None else sys.stderr
        if enabled is None:
            isatty = getattr(self.stream, "isatty", None)
            enabled = bool(isatty and isatty())
        self.enabled = enabled
        self.interval_s = interval_s
        self.max_num_iterations = max_num_iterations
        self._label = ""
        self._detail = ""
        self._started = time.perf_counter()
        self._shown = 0  # width of the line on screen
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifetime -----------------------------------------------------------------------
    def __enter__(self) -> "Progress":
        if self.enabled:
            self._thread = threading.Thread(target=self._run, name="sbax-progress", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        with self._lock:
            self._clear()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            with self._lock:
                self._draw()

    # -- what is shown ------------------------------------------------------------------
    @contextmanager
    def phase(self, label: str):
        """Shows ``label`` and the time spent in it until the block ends."""
        with self._lock:
            self._label, self._detail, self._started = label, "", time.perf_counter()
            self._draw()
        try:
            yield self
        finally:
            with self._lock:
                self._label, self._detail = "", ""
                self._clear()

    def update(self, detail: str) -> None:
        with self._lock:
            self._detail = detail
            self._draw()

    def iteration_callback(self):
        """A loop callback that shows the iteration, its cost and the trust-region radius."""

        def callback(record) -> None:
            total = f"/{self.max_num_iterations}" if self.max_num_iterations is not None else ""
            self.update(f"iteration {record.iteration}{total}  cost {record.cost:.6e}  radius "
                        f"{record.trust_region_radius:.1e}")

        return callback

    def print(self, text: str, stream: TextIO | None = None) -> None:
        """Prints a line of the command's own output without tearing the status line."""
        out = stream if stream is not None else sys.stdout
        with self._lock:
            self._clear()
            print(text, file=out, flush=True)
            self._draw()

    # -- drawing (the lock is held) -----------------------------------------------------
    def _line(self) -> str:
        if not self._label:
            return ""
        elapsed = time.perf_counter() - self._started
        parts = [self._label, self._detail, f"{elapsed:.1f} s"]
        return "  ".join(p for p in parts if p)

    def _draw(self) -> None:
        if not self.enabled:
            return
        line = self._line()
        if not line and not self._shown:
            return
        pad = max(0, self._shown - len(line))
        self.stream.write("\r" + line + " " * pad + ("\r" + line if pad else ""))
        self.stream.flush()
        self._shown = len(line)

    def _clear(self) -> None:
        if self.enabled and self._shown:
            self.stream.write("\r" + " " * self._shown + "\r")
            self.stream.flush()
            self._shown = 0
