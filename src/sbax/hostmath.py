"""Reductions of small CPU tensors on the host, without torch's per-call overhead.

A torch call costs a few microseconds whatever its size, and a small problem's trust-region
iteration makes dozens of them on arrays of a few entries (the cost, norms, the step's
finiteness, the gradient's largest entry): on a 2-parameter problem they were a third of the
solve. Up to ``FEW`` entries these functions read the tensor's Python floats (one ``tolist``,
~1 µs), up to ``SMALL`` a NumPy view of it; a larger tensor, one off the CPU or one that requires
grad gets None, and the caller keeps its torch path. The sums run in a fixed order for a given
shape (Python's left to right; NumPy's pairwise sum), so the same inputs give the same numbers
run after run.
"""

from __future__ import annotations

import itertools
import math
import operator

import numpy as np
import torch

#: Up to this many entries a tensor is read as Python floats.
FEW = 16
#: Up to this many entries a tensor is read through a NumPy view.
SMALL = 4096

_FLOATS = (torch.float32, torch.float64)


def _eligible(t: torch.Tensor, limit: int) -> bool:
    return t.numel() <= limit and t.is_cpu and not t.requires_grad and t.dtype in _FLOATS


def floats(t: torch.Tensor) -> list[float] | None:
    """The entries of a CPU tensor of at most ``FEW`` entries as Python floats (row-major), else None."""
    if not _eligible(t, FEW):
        return None
    if t.dim() == 2:
        return list(itertools.chain.from_iterable(t.tolist()))
    if t.dim() == 1:
        return t.tolist()
    return t.reshape(-1).tolist()


def host(t: torch.Tensor) -> np.ndarray | None:
    """A flat NumPy view of a CPU tensor of at most ``SMALL`` entries, else None."""
    if not _eligible(t, SMALL):
        return None
    return t.numpy().reshape(-1)


def sum_of_products(a: torch.Tensor, b: torch.Tensor) -> float | None:
    """Σ a∘b of two small CPU tensors of one shape and dtype, else None. Float32 inputs are summed
    in float32 through NumPy (as torch sums them); a float32 pair of few entries goes through
    NumPy too, since Python's floats would sum it in float64."""
    if a.dtype != b.dtype or a.shape != b.shape:
        return None
    if a.dtype == torch.float64:
        x = floats(a)
        if x is not None:
            y = x if b is a else floats(b)
            if y is not None:
                return sum(map(operator.mul, x, y))
    x = host(a)
    if x is None:
        return None
    y = x if b is a else host(b)
    if y is None:
        return None
    return float(np.multiply(x, y).sum())


def max_abs(t: torch.Tensor) -> float | None:
    """max |t| of a small CPU tensor with at least one entry, else None."""
    if not t.numel():
        return None
    x = floats(t)
    if x is not None:
        return max(map(abs, x))
    a = host(t)
    return float(np.abs(a).max()) if a is not None else None


def all_finite(t: torch.Tensor) -> bool | None:
    """Are all entries of a small CPU tensor finite (None for another tensor)?"""
    x = floats(t)
    if x is not None:
        return all(map(math.isfinite, x))
    a = host(t)
    return bool(np.isfinite(a).all()) if a is not None else None
