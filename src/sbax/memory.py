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
import functools
import os
import re
import resource
import sys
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


# The libraries of torch's CUDA wheel (the CUDA runtime, cuBLAS, cuDNN, NVRTC, ... and torch's own
# CUDA half), which a CPU solve maps because torch links them, but never runs.
CUDA_LIBRARIES = re.compile(r"/nvidia/|/lib(torch_cuda|c10_cuda|cud|cublas|cusparse|cufft|curand|cusolver|nvrtc|nvJitLink"
                            r"|nccl|nvToolsExt|cupti|nvshmem)[^/]*$")
# numba's compiler (LLVM): once a solve's kernels are loaded (the command line's warm-up) the solve
# compiles nothing, and a kernel compiled later faults back in what it runs.
COMPILER_LIBRARIES = re.compile(r"/libllvmlite[^/]*$")
_MAPPING = re.compile(r"^([0-9a-f]+)-([0-9a-f]+) (\S+) \S+ \S+ \S+\s*(.*)$")
_MADV_DONTNEED = 4


def _clean_library_mappings(pattern: re.Pattern) -> list[tuple[int, int, int]]:
    """(start, end, resident KiB) of this process's read-only or executable mappings of files whose path
    matches ``pattern`` and that hold no page of their own (smaps ``Anonymous: 0``: never written, so
    every page equals the file's)."""
    found, current = [], None
    with open("/proc/self/smaps") as f:
        for line in f:
            m = _MAPPING.match(line)
            if m:
                current = None
                if m[3] in ("r-xp", "r--p") and pattern.search(m[4]):
                    current = [int(m[1], 16), int(m[2], 16), 0, 0]
                    found.append(current)
            elif current is not None and line.startswith(("Rss:", "Anonymous:")):
                current[2 if line[0] == "R" else 3] = int(line.split()[1])
    return [(a, b, rss) for a, b, rss, anon in found if anon == 0]


def release_library_pages(pattern: re.Pattern = CUDA_LIBRARIES) -> float:
    """Drops from this process's resident set the pages of the libraries ``pattern`` names (by default
    the CUDA libraries that torch's CUDA wheel loads into every process, about 280 MB of a CPU solve's
    resident memory on torch 2.16) and returns the MiB it dropped. Only mappings that were never
    written are touched (``madvise(MADV_DONTNEED)`` on a clean private file mapping): a page used again
    is read back from the page cache as it was, so this changes the process's memory, never its results;
    a CUDA solve faults back in what it runs. 0 off Linux, where ``SBAX_KEEP_LIBRARY_PAGES`` is set, or
    where the C library refuses."""
    if not _release_enabled():
        return 0.0
    try:
        mappings = _clean_library_mappings(pattern)
        libc = ctypes.CDLL(None, use_errno=True)
        madvise = libc.madvise
    except (OSError, AttributeError):
        return 0.0
    madvise.argtypes, madvise.restype = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int], ctypes.c_int
    released = 0
    for start, end, rss in mappings:
        if madvise(start, end - start, _MADV_DONTNEED) == 0:
            released += rss
    return released / 1024.0


def _release_enabled() -> bool:
    return sys.platform.startswith("linux") and not os.environ.get("SBAX_KEEP_LIBRARY_PAGES")


@functools.lru_cache(maxsize=None)
def release_library_pages_once() -> float:
    """:func:`release_library_pages` the first time a process calls it (a Ray worker's tasks, the
    shard actors of one process), the MiB it dropped then after."""
    return release_library_pages()


class _ReleaseAroundTorchC:
    """A meta-path finder that lets ``torch._C`` (the extension whose loading maps torch's libraries)
    load as usual, and releases the CUDA libraries' pages just before it (those ``torch`` preloaded)
    and just after: so the import's own peak does not hold them either."""

    def find_spec(self, name, path, target=None):
        if name != "torch._C":
            return None
        from importlib.machinery import PathFinder

        spec = PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "create_module"):
            return spec
        create = spec.loader.create_module

        def create_module(s):
            release_library_pages()
            try:
                return create(s)
            finally:
                release_library_pages()
                with contextlib.suppress(ValueError):
                    sys.meta_path.remove(self)

        spec.loader.create_module = create_module
        return spec


def release_library_pages_at_torch_import() -> bool:
    """Arranges for :func:`release_library_pages` to run as torch loads (the command line calls this
    before it imports torch). False, doing nothing, where torch is imported already (call
    :func:`release_library_pages` then) or the release is turned off."""
    if "torch" in sys.modules or not _release_enabled():
        return False
    if not any(isinstance(finder, _ReleaseAroundTorchC) for finder in sys.meta_path):
        sys.meta_path.insert(0, _ReleaseAroundTorchC())
    return True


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
