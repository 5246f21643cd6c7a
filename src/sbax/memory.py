"""Peak resident memory by phase, for the solve's report.

Linux keeps a process's peak resident set (``VmHWM`` in ``/proc/self/status``) and lets the
process reset it (writing ``5`` to ``/proc/self/clear_refs``). A :class:`MemoryMeter` reads and
resets it at each phase boundary, so each phase's figure is the true peak inside that phase, not
a sample; the process's peak is the largest of them. Where the reset is refused (another kernel,
a sandbox) each figure is the peak since the start, which is still an upper bound and still the
right overall peak; ``exact_phases`` says which of the two the report holds.

>>> meter = MemoryMeter()
>>> with meter.phase("work"):
...     block = bytearray(64 << 20)
>>> meter.phases["work"]["peak_rss_mb"] >= 64 or not meter.exact_phases
True
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import resource
from collections.abc import Iterator

# glibc's mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD = 1 << 20


def give_back_freed_arrays(threshold: int = MMAP_THRESHOLD) -> bool:
    """Has glibc serve every allocation of ``threshold`` bytes or more (arrays, tensors) with its
    own ``mmap``, so that freeing it returns the memory to the system at once. glibc's default
    raises that threshold each time such a block is freed (up to 32 MB), after which the
    iteration's temporaries come from the heap, which fragments and keeps growing: on a 1.1M
    observation LM solve the peak grew 1.03 → 1.46 GB over ten iterations with the default and
    stays at 1.30 GB with a fixed threshold. Process-wide, so the CLI calls it, not the library.
    False where the C library is not glibc."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, int(threshold))) and bool(mallopt(_M_TRIM_THRESHOLD, 2 * int(threshold)))


def _status_mb(key: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM) since start or the last reset, in MiB."""
    value = _status_mb("VmHWM:")
    return value if value is not None else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def rss_mb() -> float:
    """This process's resident memory now (VmRSS), in MiB (0 where unknown)."""
    value = _status_mb("VmRSS:")
    return value if value is not None else 0.0


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class MemoryMeter:
    """Peaks per named phase (``phase``) and per iteration (``mark``, from an iteration callback)."""

    def __init__(self) -> None:
        self.phases: dict[str, dict[str, float]] = {}
        self.iteration_peaks_mb: list[float] = []
        self._peak = peak_rss_mb()  # the start-up (interpreter and imports) before the first phase
        self._phase_peak = 0.0
        self.phases["start-up"] = {"peak_rss_mb": self._peak, "end_rss_mb": rss_mb()}
        self.exact_phases = _reset_peak()

    @property
    def peak_mb(self) -> float:
        """The process's peak so far: the largest phase peak, and the current one."""
        return max(self._peak, peak_rss_mb())

    def _take(self) -> float:
        value = peak_rss_mb()
        self._peak = max(self._peak, value)
        self._phase_peak = max(self._phase_peak, value)
        if self.exact_phases:
            _reset_peak()
        return value

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Phases follow each other (they do not nest); marks inside one count towards its peak."""
        self._take()  # what came before belongs to the earlier phase
        self._phase_peak = 0.0
        try:
            yield
        finally:
            self._take()
            peak = self._phase_peak
            old = self.phases.get(name)
            self.phases[name] = {"peak_rss_mb": max(peak, old["peak_rss_mb"]) if old else peak, "end_rss_mb": rss_mb()}

    def mark(self, _record=None) -> None:
        """An iteration callback: the peak since the previous mark (the first: setup and iteration 0)."""
        self.iteration_peaks_mb.append(self._take())

    def to_dict(self) -> dict:
        return {"peak_rss_mb": self.peak_mb, "exact_phases": self.exact_phases, "phases": self.phases,
                "iteration_peak_rss_mb": list(self.iteration_peaks_mb)}
