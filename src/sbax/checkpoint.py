"""Checkpoints of a running solve: the loop's :class:`TrustRegionState` in a folder.

``DIR/state.pt`` holds the state (``TrustRegionState.to_dict()``) and a fingerprint of the
problem and the options it belongs to, written with ``torch.save`` into a temporary file and
renamed over the old one, so a solve killed at any moment leaves the previous checkpoint or
the new one, never half of one. ``DIR/checkpoint.json`` repeats the iteration, cost and
fingerprint for people (it is informational; ``state.pt`` is what is read). Reading uses
``torch.load(weights_only=True)``: tensors, numbers, strings, lists and dicts, no code.

The fingerprint names what must match for a resumed solve to reach the unbroken solve's
result: the problem's sizes, a digest of its data and initial values, the loss and every
solver option except the iteration limit, the time limit and the thread count (those may
change on resume). A mismatch is reported as :class:`SbaxInputError` naming the key.

>>> import tempfile, torch
>>> from sbax.minimizers.state import TrustRegionState
>>> state = TrustRegionState(iteration=2, values={"x": torch.zeros(3, 1)}, cost=1.0, initial_cost=4.0,
...                          scaling={"x": torch.ones(3, 1)}, strategy={"radius": 1e4})
>>> folder = tempfile.mkdtemp()
>>> write_checkpoint(folder, state, {"problem": "demo"})
>>> read_checkpoint(folder, {"problem": "demo"}).iteration
2
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sbax.errors import SbaxInputError
from sbax.io._text import atomic_write_bytes
from sbax.minimizers.state import TrustRegionState

STATE_FILE = "state.pt"
INFO_FILE = "checkpoint.json"
FREE_OPTIONS = ("max_num_iterations", "max_solver_time_in_seconds", "num_threads")  # may change on resume


def digest(*arrays) -> str:
    """sha256 over the bytes of arrays or tensors (float64 views, so dtype changes show)."""
    h = hashlib.sha256()
    for a in arrays:
        if isinstance(a, torch.Tensor):
            a = a.detach().to("cpu")
            a = a.numpy() if a.dtype != torch.bfloat16 else a.float().numpy()
        a = np.ascontiguousarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def problem_fingerprint(problem, options_given: dict[str, Any], extra: dict[str, Any] | None = None) -> dict[str, str]:
    """What a checkpoint must agree with: sizes, data and initial values, options (see the module docstring)."""
    fp: dict[str, str] = {}
    for name, group in problem.parameter_groups.items():
        fp[f"group.{name}"] = f"{tuple(group.values.shape)} {str(group.values.dtype)} {digest(group.values)}"
    for rg in problem.residual_groups:
        data = [rg.data] if isinstance(rg.data, torch.Tensor) else []
        fp[f"residuals.{rg.name}"] = f"{rg.loss!r} {digest(*rg.indices, *data)}"
    for key, value in options_given.items():
        if key not in FREE_OPTIONS:
            fp[f"option.{key}"] = str(value)
    for key, value in (extra or {}).items():
        fp[f"option.{key}"] = str(value)
    return fp


def write_checkpoint(directory: str | os.PathLike, state: TrustRegionState, fingerprint: dict[str, str]) -> None:
    """Writes ``state`` atomically into ``directory`` (created if needed)."""
    directory = Path(directory)
    payload = {"state": state.to_dict(), "fingerprint": dict(fingerprint)}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    atomic_write_bytes(directory / STATE_FILE, lambda f: f.write(buffer.getvalue()))
    info = {"iteration": state.iteration, "cost": state.cost, "initial_cost": state.initial_cost,
            "elapsed_s": state.elapsed_s, "fingerprint": fingerprint}
    atomic_write_bytes(directory / INFO_FILE, lambda f: f.write(json.dumps(info, indent=1).encode()))


def read_checkpoint(directory: str | os.PathLike, fingerprint: dict[str, str] | None = None) -> TrustRegionState:
    """Reads the state in ``directory``; with ``fingerprint``, checks that it belongs to this solve."""
    path = Path(directory) / STATE_FILE
    if not Path(directory).is_dir():
        raise SbaxInputError(str(directory), "no such checkpoint folder")
    if not path.exists():
        raise SbaxInputError(str(path), "no checkpoint here (was the solve started with --checkpoint?)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        state = TrustRegionState.from_dict(payload["state"])
        saved = dict(payload["fingerprint"])
    except SbaxInputError:
        raise
    except Exception as exc:  # a foreign or damaged file: torch, pickle and zip errors vary
        raise SbaxInputError(str(path), f"not a readable sbax checkpoint ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    if fingerprint is not None:
        differ = [key for key in sorted(set(saved) | set(fingerprint)) if saved.get(key) != fingerprint.get(key)]
        if differ:
            what = "; ".join(f"{key} was {_short(saved.get(key))}, now {_short(fingerprint.get(key))}" for key in differ[:4])
            more = f" (and {len(differ) - 4} more)" if len(differ) > 4 else ""
            raise SbaxInputError(str(path), f"the checkpoint belongs to another solve: {what}{more}")
    return state


def _short(value: str | None) -> str:
    if value is None:
        return "absent"
    return repr(value if len(value) <= 60 else value[:57] + "...")


class Checkpointer:
    """A state callback that writes every ``every`` iterations, and the last state on ``close()``.

    The state the loop reports is the one at the top of an iteration, so the checkpoint a
    killed or interrupted solve leaves repeats at most the iteration that was running.
    """

    def __init__(self, directory: str | os.PathLike, fingerprint: dict[str, str], every: int = 1):
        if every < 1:
            raise ValueError(f"--checkpoint-every must be >= 1, got {every}")
        self.directory = Path(directory)
        self.fingerprint = fingerprint
        self.every = every
        self.latest: TrustRegionState | None = None
        self.written: int | None = None
        self.num_written = 0

    def __call__(self, state: TrustRegionState) -> None:
        self.latest = state
        if state.iteration % self.every == 0 and state.iteration != self.written:
            self._write(state)

    def _write(self, state: TrustRegionState) -> None:
        write_checkpoint(self.directory, state, self.fingerprint)
        self.written = state.iteration
        self.num_written += 1

    def close(self) -> None:
        """Writes the last state seen, if it is not on disk yet."""
        if self.latest is not None and self.latest.iteration != self.written:
            self._write(self.latest)
