"""Phase timers with call counts (the summary's "time, calls" table)."""

from __future__ import annotations

import time

import torch


class PhaseTimes:
    """Accumulates wall time and call counts per named phase.

    CUDA work is asynchronous, so a phase that ran on a CUDA device is synchronised before
    its clock stops — and only then (``device`` is the device of the phase's tensors).
    """

    def __init__(self) -> None:
        self.times: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._cuda: dict[object, bool] = {}  # device -> is it a CUDA device (found once per device)

    def phase(self, name: str, device: torch.device | str | None = None) -> _Phase:
        """``with times.phase(name, device): ...`` adds the block's wall time and one call to ``name``."""
        cuda = self._cuda.get(device)
        if cuda is None:
            cuda = self._cuda[device] = device is not None and torch.device(device).type == "cuda"
        return _Phase(self, name, device, cuda)

    def restore(self, saved: dict[str, dict[str, float]]) -> None:
        """Continues from ``to_dict()`` output (a resumed solve adds to the times before it)."""
        self.times = {k: float(v["time_s"]) for k, v in saved.items()}
        self.calls = {k: int(v["calls"]) for k, v in saved.items()}

    def to_dict(self) -> dict[str, dict[str, float]]:
        return {k: {"time_s": self.times[k], "calls": self.calls[k]} for k in self.times}


class _Phase:
    """One timed block of :meth:`PhaseTimes.phase` (a plain context manager: a generator-based
    one costs more than a small solve's whole residual evaluation)."""

    __slots__ = ("times", "name", "cuda", "device", "start")

    def __init__(self, times: PhaseTimes, name: str, device, cuda: bool) -> None:
        self.times, self.name, self.device, self.cuda = times, name, device, cuda

    def __enter__(self) -> _Phase:
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            torch.cuda.synchronize(self.device)
        t = self.times
        t.times[self.name] = t.times.get(self.name, 0.0) + time.perf_counter() - self.start
        t.calls[self.name] = t.calls.get(self.name, 0) + 1
