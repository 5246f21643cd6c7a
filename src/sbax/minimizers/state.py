"""The trust-region loop's state at the top of an iteration: what a checkpoint holds.

The loop is a function of this state. Started from a :class:`TrustRegionState` taken at the
top of iteration k, it recomputes the linearisation at ``values`` (deterministic) and runs
exactly the iterations the unbroken solve would have run, so a resumed solve ends at the same
point, bit for bit on CPU. What cannot be recomputed is stored: the current values and cost,
the Jacobi scaling fixed at iteration 0, the strategy's radius and decrease factor (Dog-leg:
μ and whether the last Gauss–Newton step is reused), the consecutive invalid-step count, the
records so far, the solver time already spent, and the state of components with memory across
iterations (STBA's clusterer).

``to_dict`` / ``from_dict`` turn it into plain tensors, numbers, strings, lists and dicts, which
``torch.save`` writes and ``torch.load(weights_only=True)`` reads back without unpickling code.

>>> import torch
>>> s = TrustRegionState(iteration=3, values={"x": torch.ones(2, 1)}, cost=1.5, initial_cost=9.0,
...                      scaling={"x": torch.ones(2, 1)}, strategy={"radius": 10.0})
>>> TrustRegionState.from_dict(s.to_dict()).strategy["radius"]
10.0
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import torch

from sbax.summary import IterationSummary

STATE_VERSION = 1


@dataclass
class TrustRegionState:
    """The loop's state at the top of iteration ``iteration + 1`` (``iteration`` steps done)."""

    iteration: int
    values: dict[str, torch.Tensor]  # the current point: the best accepted so far
    cost: float
    initial_cost: float
    scaling: dict[str, torch.Tensor]  # Jacobi scaling S, fixed at iteration 0
    strategy: dict[str, Any]  # TrustRegionStrategy.state_dict()
    num_consecutive_invalid_steps: int = 0
    records: list[IterationSummary] = field(default_factory=list)
    elapsed_s: float = 0.0  # solver time spent before this state
    phase_times: dict[str, dict[str, float]] = field(default_factory=dict)
    components: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> component.state_dict()

    def to_dict(self) -> dict[str, Any]:
        def cpu(d):
            return {k: v.detach().to("cpu").clone() for k, v in d.items()}

        return {
            "version": STATE_VERSION,
            "iteration": int(self.iteration),
            "values": cpu(self.values),
            "cost": float(self.cost),
            "initial_cost": float(self.initial_cost),
            "scaling": cpu(self.scaling),
            "strategy": dict(self.strategy),
            "num_consecutive_invalid_steps": int(self.num_consecutive_invalid_steps),
            "records": [dataclasses.asdict(r) for r in self.records],
            "elapsed_s": float(self.elapsed_s),
            "phase_times": {k: dict(v) for k, v in self.phase_times.items()},
            "components": {k: dict(v) for k, v in self.components.items()},
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrustRegionState":
        if d.get("version") != STATE_VERSION:
            raise ValueError(f"unsupported trust-region state version {d.get('version')!r}, expected {STATE_VERSION}")
        return cls(
            iteration=int(d["iteration"]),
            values=dict(d["values"]),
            cost=float(d["cost"]),
            initial_cost=float(d["initial_cost"]),
            scaling=dict(d["scaling"]),
            strategy=dict(d["strategy"]),
            num_consecutive_invalid_steps=int(d["num_consecutive_invalid_steps"]),
            records=[IterationSummary(**r) for r in d["records"]],
            elapsed_s=float(d["elapsed_s"]),
            phase_times={k: dict(v) for k, v in d["phase_times"].items()},
            components={k: dict(v) for k, v in d["components"].items()},
        )

    def to(self, device, dtype=None) -> "TrustRegionState":
        """The same state with its tensors on ``device`` (and floating tensors in ``dtype``)."""

        def move(d):
            return {k: v.to(device=device, dtype=dtype if dtype is not None and v.is_floating_point() else v.dtype)
                    for k, v in d.items()}

        return dataclasses.replace(self, values=move(self.values), scaling=move(self.scaling))
