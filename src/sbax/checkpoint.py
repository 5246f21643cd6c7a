"""Checkpoints of a running solve: the loop's :class:`TrustRegionState` in a folder.

``DIR/state.pt`` holds the state (``TrustRegionState.to_dict()``) and a fingerprint of the
problem and the options it belongs to, serialised with ``torch.save`` behind a two-line
header that carries the SHA-256 and the length of those bytes (torch does not check its
archive's CRCs, so a damaged tensor would otherwise load). It is written into a temporary
file and renamed over the old one, so a solve killed at any moment leaves the previous
checkpoint or the new one, never half of one. ``DIR/checkpoint.json`` repeats the iteration,
cost and fingerprint for people (it is informational; ``state.pt`` is what is read). Reading
checks the checksum, then uses ``torch.load(weights_only=True)`` (tensors, numbers, strings,
lists and dicts, no code), then every field's type, shape and range; given the problem, the
cost is recomputed from the restored values and compared with the stored one. Anything wrong
is one :class:`SbaxInputError` naming the file: a checkpoint is never resumed on trust.

The fingerprint names what must match for a resumed solve to reach the unbroken solve's
result: the problem's sizes, a digest of its data and initial values, the loss and every
solver option except the iteration limit, the time limit and the thread count (those may
change on resume). A mismatch is reported as :class:`SbaxInputError` naming the key.

>>> import tempfile, torch
>>> from sbax.minimizers.state import TrustRegionState
>>> from sbax.summary import IterationSummary
>>> state = TrustRegionState(iteration=1, values={"x": torch.zeros(3, 1)}, cost=1.0, initial_cost=4.0,
...                          scaling={"x": torch.ones(3, 1)}, strategy={"radius": 1e4},
...                          records=[IterationSummary(0, 4.0), IterationSummary(1, 1.0)])
>>> folder = tempfile.mkdtemp()
>>> write_checkpoint(folder, state, {"problem": "demo"})
>>> read_checkpoint(folder, {"problem": "demo"}).iteration
1
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sbax.errors import SbaxInputError
from sbax.io._text import atomic_write_bytes
from sbax.minimizers.state import TrustRegionState
from sbax.summary import IterationSummary

log = logging.getLogger(__name__)

STATE_FILE = "state.pt"
INFO_FILE = "checkpoint.json"
MAGIC = b"sbax-checkpoint 2\n"  # then b"sha256 <64 hex digits> <length>\n" and the torch.save bytes
COST_RTOL = {torch.float64: 1e-9, torch.float32: 1e-4}  # recomputed vs stored cost (thread count may change)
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
    body = buffer.getvalue()
    header = MAGIC + f"sha256 {hashlib.sha256(body).hexdigest()} {len(body)}\n".encode()
    atomic_write_bytes(directory / STATE_FILE, lambda f: (f.write(header), f.write(body)))
    info = {"iteration": state.iteration, "cost": state.cost, "initial_cost": state.initial_cost,
            "elapsed_s": state.elapsed_s, "fingerprint": fingerprint}
    atomic_write_bytes(directory / INFO_FILE, lambda f: f.write(json.dumps(info, indent=1).encode()))


def read_checkpoint(directory: str | os.PathLike, fingerprint: dict[str, str] | None = None, *, problem=None,
                    options=None) -> TrustRegionState:
    """Reads and verifies the state in ``directory`` (see the module docstring).

    With ``fingerprint``, checks that it belongs to this solve; with ``problem``, that its
    values and scaling fit the problem and that their cost is the stored one; with ``options``
    (``TrustRegionOptions``), that the strategy's state is the one that strategy keeps."""
    path = Path(directory) / STATE_FILE
    if not Path(directory).is_dir():
        raise SbaxInputError(str(directory), "no such checkpoint folder")
    if not path.exists():
        raise SbaxInputError(str(path), "no checkpoint here (was the solve started with --checkpoint?)")
    body = _verified_body(path)
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch, pickle and zip errors vary
        raise SbaxInputError(str(path),
                             f"not a readable sbax checkpoint ({type(exc).__name__}: {_first_line(exc)})") from None
    try:
        _check_payload(payload)
        state = TrustRegionState.from_dict(payload["state"])
    except Exception as exc:  # untrusted data: whatever fails in building the state, it is damaged
        raise SbaxInputError(str(path), f"damaged checkpoint: {_first_line(exc)}") from None
    saved = dict(payload["fingerprint"])
    if fingerprint is not None:
        differ = [key for key in sorted(set(saved) | set(fingerprint)) if saved.get(key) != fingerprint.get(key)]
        if differ:
            what = "; ".join(f"{key} was {_short(saved.get(key))}, now {_short(fingerprint.get(key))}"
                             for key in differ[:4])
            more = f" (and {len(differ) - 4} more)" if len(differ) > 4 else ""
            raise SbaxInputError(str(path), f"the checkpoint belongs to another solve: {what}{more}")
    try:
        if options is not None:
            _check_strategy(state, options)
        if problem is not None:
            _check_fits(state, problem)
    except ValueError as exc:
        raise SbaxInputError(str(path), f"damaged checkpoint: {_first_line(exc)}") from None
    return state


def _first_line(exc: BaseException) -> str:
    text = str(exc)
    return text.splitlines()[0] if text else type(exc).__name__


def _verified_body(path: Path) -> bytes:
    """The serialised state, after its length and SHA-256 are checked against the header."""
    from sbax.io._text import read_bytes

    data = read_bytes(path)  # a regular file only
    if not data.startswith(MAGIC):
        hint = ("written by an sbax without checksums, or not a checkpoint" if data[:2] == b"PK"
                else "no sbax checkpoint header")
        raise SbaxInputError(str(path), f"not a readable sbax checkpoint ({hint})")
    end = data.find(b"\n", len(MAGIC), len(MAGIC) + 128)
    parts = data[len(MAGIC):end].split(b" ") if end > 0 else []
    if len(parts) != 3 or parts[0] != b"sha256" or len(parts[1]) != 64 or not parts[2].isdigit():
        raise SbaxInputError(str(path), "damaged checkpoint: the checksum line is not 'sha256 <digest> <length>'")
    body = data[end + 1:]
    if len(body) != int(parts[2]):
        raise SbaxInputError(str(path),
                             f"damaged checkpoint: {len(body)} bytes of state, "
                             f"the header says {int(parts[2])} (truncated?)")
    if hashlib.sha256(body).hexdigest().encode() != parts[1]:
        raise SbaxInputError(str(path),
                             "damaged checkpoint: the SHA-256 of the state does not match the one stored with it")
    return body


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_float(value) -> bool:
    return isinstance(value, float)


def _check_tensors(name: str, tensors, *, positive: bool = False) -> None:
    if not isinstance(tensors, dict) or not tensors:
        raise ValueError(f"{name} must be a non-empty dict of tensors, found {type(tensors).__name__}")
    for key, t in tensors.items():
        if not isinstance(key, str) or not isinstance(t, torch.Tensor):
            raise ValueError(f"{name}[{key!r}] must be a tensor, found {type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"{name}[{key!r}] must hold floating-point numbers, found {t.dtype}")
        if t.dim() != 2:
            raise ValueError(f"{name}[{key!r}] must be a [k, d] table, found shape {tuple(t.shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name}[{key!r}] holds non-finite numbers")
        if positive and not bool((t > 0).all()):
            raise ValueError(f"{name}[{key!r}] must be positive")


def _check_payload(payload) -> None:
    """Every field's type and range, before anything is built from it (ValueError / TypeError)."""
    if (not isinstance(payload, dict) or not isinstance(payload.get("state"), dict)
            or not isinstance(payload.get("fingerprint"), dict)):
        raise ValueError("expected {'state': ..., 'fingerprint': ...}")
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in payload["fingerprint"].items()):
        raise ValueError("the fingerprint must map strings to strings")
    d = payload["state"]
    if not _is_int(d.get("version")):
        raise ValueError(f"version must be an integer, found {type(d.get('version')).__name__}")
    for key in ("iteration", "num_consecutive_invalid_steps"):
        if not _is_int(d.get(key)) or d[key] < 0:
            raise ValueError(f"{key} must be a non-negative integer, found {d.get(key)!r}")
    for key in ("cost", "initial_cost", "elapsed_s"):
        if not _is_float(d.get(key)) or not math.isfinite(d[key]) or d[key] < 0:
            raise ValueError(f"{key} must be a finite non-negative float, found {d.get(key)!r}")
    if d["cost"] > d["initial_cost"]:
        raise ValueError(f"cost {d['cost']!r} is above the initial cost {d['initial_cost']!r} (the loop only descends)")
    _check_tensors("values", d.get("values"))
    _check_tensors("scaling", d.get("scaling"), positive=True)
    if set(d["scaling"]) != set(d["values"]):
        raise ValueError(f"scaling has groups {sorted(d['scaling'])}, values {sorted(d['values'])}")
    for key, t in d["scaling"].items():
        if t.shape != d["values"][key].shape:
            raise ValueError(f"scaling[{key!r}] has shape {tuple(t.shape)}, values[{key!r}] "
                             f"{tuple(d['values'][key].shape)}")
    strategy = d.get("strategy")
    if not isinstance(strategy, dict) or not _is_float(strategy.get("radius")):
        raise ValueError(f"strategy must hold a float radius, found {strategy!r}"[:200])
    for key, value in strategy.items():
        if not (isinstance(value, bool) or (_is_float(value) and math.isfinite(value) and value > 0)):
            raise ValueError(f"strategy[{key!r}] must be a positive finite float or a bool, found {value!r}")
    records = d.get("records")
    if not isinstance(records, list) or len(records) != d["iteration"] + 1:
        raise ValueError(f"records must list iterations 0..{d['iteration']}, found {type(records).__name__} "
                         f"of {len(records) if isinstance(records, list) else '?'}")
    names = {f.name for f in dataclasses.fields(IterationSummary)}
    for k, r in enumerate(records):
        if not isinstance(r, dict) or not set(r) <= names or r.get("iteration") != k or not _is_float(r.get("cost")):
            raise ValueError(f"records[{k}] is not the record of iteration {k}")
    if records[-1]["cost"] != d["cost"] or records[0]["cost"] != d["initial_cost"]:
        raise ValueError("the records' costs disagree with the stored cost or initial cost")
    for key in ("phase_times", "components"):
        if (not isinstance(d.get(key), dict)
                or not all(isinstance(k, str) and isinstance(v, dict) for k, v in d[key].items())):
            raise ValueError(f"{key} must be a dict of dicts")
    for phase in d["phase_times"].values():
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
                   for v in phase.values()):
            raise ValueError("phase_times must hold finite non-negative numbers")
    clustering = d["components"].get("clustering", {})
    labels = clustering.get("labels")
    if labels is not None and (not isinstance(labels, list) or not all(_is_int(v) and v >= 0 for v in labels)):
        raise ValueError("components['clustering']['labels'] must be a list of non-negative integers")
    iteration = clustering.get("iteration")
    if iteration is not None and (not _is_int(iteration) or iteration < 0):
        raise ValueError("components['clustering']['iteration'] must be a non-negative integer")


def _check_strategy(state: TrustRegionState, options) -> None:
    """The strategy's state has exactly the fields, of the types, the strategy keeps."""
    from sbax.minimizers.options import TrustRegionStrategyType
    from sbax.minimizers.strategies import DoglegStrategy, LevenbergMarquardtStrategy

    kind = DoglegStrategy if options.strategy == TrustRegionStrategyType.DOGLEG else LevenbergMarquardtStrategy
    fresh = kind(options, None).state_dict()
    if set(fresh) != set(state.strategy):
        raise ValueError(f"the strategy's state has {sorted(state.strategy)}, {kind.__name__} keeps {sorted(fresh)}")
    for key, value in fresh.items():
        if isinstance(value, bool) != isinstance(state.strategy[key], bool):
            raise ValueError(f"strategy[{key!r}] must be a {type(value).__name__}, found {state.strategy[key]!r}")
    if not state.strategy["radius"] <= options.max_trust_region_radius:
        raise ValueError(f"the trust-region radius {state.strategy['radius']!r} is above the largest allowed "
                         f"({options.max_trust_region_radius:g})")
    if "decrease_factor" in state.strategy and not state.strategy["decrease_factor"] >= 2.0:
        raise ValueError(f"the LM decrease factor {state.strategy['decrease_factor']!r} is below 2, where it starts")
    if state.num_consecutive_invalid_steps > options.max_num_consecutive_invalid_steps:
        raise ValueError(f"num_consecutive_invalid_steps {state.num_consecutive_invalid_steps} is above the limit "
                         f"{options.max_num_consecutive_invalid_steps}, where the solve would have ended")


def _check_fits(state: TrustRegionState, problem) -> None:
    """Groups and shapes as the problem's; the stored costs are those of the restored values."""
    from sbax.evaluator import Evaluator

    groups = problem.parameter_groups
    if set(state.values) != set(groups):
        raise ValueError(f"the state has parameter groups {sorted(state.values)}, the problem {sorted(groups)}")
    for name, group in groups.items():
        if tuple(state.values[name].shape) != tuple(group.values.shape):
            raise ValueError(f"values[{name!r}] has shape {tuple(state.values[name].shape)}, the problem's "
                             f"{tuple(group.values.shape)}")
    labels = state.components.get("clustering", {}).get("labels")
    if labels is not None and "cameras" in groups and len(labels) != groups["cameras"].values.shape[0]:
        raise ValueError(f"the saved clustering has {len(labels)} labels for {groups['cameras'].values.shape[0]} "
                         "cameras")
    first = next(iter(groups.values())).values
    rtol = COST_RTOL.get(first.dtype, 1e-4)
    evaluator = Evaluator(problem)
    restored = {n: v.to(device=first.device, dtype=first.dtype) for n, v in state.values.items()}
    for what, stored, values in (("cost", state.cost, restored),
                                 ("initial cost", state.initial_cost, problem.values())):
        cost = float(evaluator.cost(values))
        if not math.isfinite(cost) or abs(cost - stored) > rtol * max(abs(stored), 1e-300):
            raise ValueError(f"the stored {what} {stored:.9e} is not the {what} of the stored values ({cost:.9e})"
                             if what == "cost"
                             else f"the stored initial cost {stored:.9e} is not the problem's ({cost:.9e})")


def _short(value: str | None) -> str:
    if value is None:
        return "absent"
    return repr(value if len(value) <= 60 else value[:57] + "...")


class Checkpointer:
    """A state callback that writes every ``every`` iterations, and the last state on ``close()``.
    A write that fails (full disk) is logged once and kept in ``error``; the solve goes on.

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
        self.error: str | None = None  # why the last write failed (the solve goes on without it)

    def __call__(self, state: TrustRegionState) -> None:
        self.latest = state
        if state.iteration % self.every == 0 and state.iteration != self.written:
            self._write(state)

    def _write(self, state: TrustRegionState) -> None:
        try:
            write_checkpoint(self.directory, state, self.fingerprint)
        except OSError as exc:  # a full disk or a folder gone: the solve and its --output go on
            if self.error is None:
                log.warning("cannot write the checkpoint in %s: %s; the solve goes on without it", self.directory,
                            exc.strerror or exc)
            self.error = exc.strerror or str(exc)
            return
        self.error = None
        self.written = state.iteration
        self.num_written += 1

    def close(self) -> None:
        """Writes the last state seen, if it is not on disk yet."""
        if self.latest is not None and self.latest.iteration != self.written:
            self._write(self.latest)
