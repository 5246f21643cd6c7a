"""Phase timers with call counts (the summary's "time, calls" table)."""

from __future__ import annotations

import time
from contextlib import contextmanager

import torch


class PhaseTimes:
    """Accumulates wall time and call counts per named phase.

    CUDA work is asynchronous, so a phase that ran on a CUDA device is synchronised before
    its clock stops — and only then (``device`` is the device of the phase's tensors).
    """

    def __init__(self) -> None:
        self.times: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    @contextmanager
    def phase(self, name: str, device: torch.device | str | None = None):
        start = time.perf_counter()
        try:
            yield
        finally:
            if device is not None and torch.device(device).type == "cuda":
                torch.cuda.synchronize(device)
            self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - start
            self.calls[name] = self.calls.get(name, 0) + 1

    def restore(self, saved: dict[str, dict[str, float]]) -> None:
        """Continues from ``to_dict()`` output (a resumed solve adds to the times before it)."""
        self.times = {k: float(v["time_s"]) for k, v in saved.items()}
        self.calls = {k: int(v["calls"]) for k, v in saved.items()}

    def to_dict(self) -> dict[str, dict[str, float]]:
        return {k: {"time_s": self.times[k], "calls": self.calls[k]} for k in self.times}


def peak_rss_mb() -> float:
    """This process's own peak resident memory (VmHWM), in MiB."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
