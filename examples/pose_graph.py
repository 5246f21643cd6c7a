"""A problem that is not bundle adjustment: 2-D pose-graph SLAM through the general API.

Poses (x, y, θ) along a loop, odometry between consecutive poses and loop closures between
poses that revisit a place, all measured with noise; the first pose is held fixed (the
gauge). The residual of an edge i → j with measurement (Δx, Δy, Δθ) is

    r = [R(θ_i)ᵀ (t_j − t_i) − Δt,  wrap(θ_j − θ_i − Δθ)],

each component divided by its standard deviation. Starting from dead reckoning (the
odometry chained), LM brings the cost down to the noise level.

DeepLM's domain decomposition (``method="ddlm"``) with global reinitialisation (Eq. 5) needs a
descriptor that moves a whole block of poses without changing the residuals inside it: a 2-D
rigid transform t = (φ, τx, τy) acting on a pose as ``(R(φ) (x, y) + τ, θ + φ)``. Then
``R(θ_i + φ)ᵀ (R(φ) (t_j − t_i)) = R(θ_i)ᵀ (t_j − t_i)`` and θ_j − θ_i is unchanged, so every
relative-pose residual between two poses of one block is unchanged (:func:`rigid_2d`,
:data:`POSE_DESCRIPTOR`). ``python examples/pose_graph.py`` solves with LM, ddlm and ddlm with
global reinitialisation.
"""

import math

import torch

import sbax


def relative_pose_error(pose_i, pose_j, measured):
    """measured: [q, 5] = (Δx, Δy, Δθ, σ_t, σ_θ)."""
    c, s = torch.cos(pose_i[:, 2:3]), torch.sin(pose_i[:, 2:3])
    d = pose_j[:, :2] - pose_i[:, :2]
    local = torch.cat([c * d[:, :1] + s * d[:, 1:], -s * d[:, :1] + c * d[:, 1:]], 1)
    angle = pose_j[:, 2:3] - pose_i[:, 2:3] - measured[:, 2:3]
    wrapped = torch.atan2(torch.sin(angle), torch.cos(angle))
    return torch.cat([(local - measured[:, :2]) / measured[:, 3:4], wrapped / measured[:, 4:5]], 1)


def _relative(a, b):
    c, s = torch.cos(a[:, 2]), torch.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    dth = torch.atan2(torch.sin(b[:, 2] - a[:, 2]), torch.cos(b[:, 2] - a[:, 2]))
    return torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth], 1)


def synthetic_loop(num_poses: int = 400, num_laps: int = 2, sigma_t: float = 0.05, sigma_theta: float = 0.01, seed: int = 0):
    """Ground truth, edges (i, j), measurements [q, 5] and the dead-reckoning start."""
    g = torch.Generator().manual_seed(seed)
    per_lap = num_poses // num_laps
    phase = torch.arange(num_poses, dtype=torch.float64) * (2 * math.pi / per_lap)
    radius = 10.0 + 0.5 * torch.arange(num_poses, dtype=torch.float64) / per_lap
    truth = torch.stack([radius * torch.cos(phase), radius * torch.sin(phase), phase + math.pi / 2], 1)
    odo = torch.stack([torch.arange(num_poses - 1), torch.arange(1, num_poses)], 1)
    later = torch.arange(per_lap, num_poses)
    loops = torch.stack([later - per_lap, later], 1)[::4]  # every 4th pose of a later lap sees the earlier one
    edges = torch.cat([odo, loops])
    noise = torch.randn(edges.shape[0], 3, generator=g, dtype=torch.float64) * torch.tensor([sigma_t, sigma_t, sigma_theta], dtype=torch.float64)
    meas = _relative(truth[edges[:, 0]], truth[edges[:, 1]]) + noise
    sig = torch.tensor([sigma_t, sigma_theta], dtype=torch.float64).expand(edges.shape[0], 2)
    start = [truth[0]]
    for k in range(num_poses - 1):  # dead reckoning: chain the odometry (a setup loop, not a solver path)
        x, y, th = start[-1]
        dx, dy, dth = meas[k]
        start.append(torch.stack([x + math.cos(th) * dx - math.sin(th) * dy, y + math.sin(th) * dx + math.cos(th) * dy, th + dth]))
    return truth, edges, torch.cat([meas, sig], 1), torch.stack(start)


def rigid_2d(descriptor, poses):
    """``t ∘ pose``: descriptor [n, 3] = (φ, τx, τy), poses [n, 3] = (x, y, θ) -> [n, 3]."""
    c, s = torch.cos(descriptor[:, :1]), torch.sin(descriptor[:, :1])
    x, y = poses[:, :1], poses[:, 1:2]
    return torch.cat([c * x - s * y + descriptor[:, 1:2], s * x + c * y + descriptor[:, 2:3], poses[:, 2:3] + descriptor[:, :1]], 1)


POSE_DESCRIPTOR = sbax.Descriptor(size=3, transforms={"poses": rigid_2d}, name="rigid-2d")


def ddlm_options(global_reinit: bool = True, num_clusters: int = 17, max_num_epochs: int = 20, seed: int = 0) -> sbax.SolverOptions:
    """ddlm on the pose graph, with the 2-D rigid descriptor when ``global_reinit``."""
    return sbax.SolverOptions(method="ddlm", seed=seed, decomposition=sbax.DecompositionOptions(
        num_clusters=num_clusters, max_num_epochs=max_num_epochs, global_reinit=global_reinit,
        descriptor=POSE_DESCRIPTOR))


def build_problem(num_poses: int = 400, seed: int = 0) -> sbax.Problem:
    _, edges, measured, start = synthetic_loop(num_poses, seed=seed)
    problem = sbax.Problem()
    fixed = torch.zeros(num_poses, dtype=torch.bool)
    fixed[0] = True  # the gauge
    problem.add_variable("poses", start, constant=fixed)
    problem.add_residuals(relative_pose_error, [("poses", edges[:, 0]), ("poses", edges[:, 1])], data=measured, name="edges")
    return problem


if __name__ == "__main__":
    problem = build_problem()
    _, summary = sbax.solve(problem, sbax.SolverOptions(method="lm"))
    print(f"lm:                 {summary.brief_report()}")
    for reinit in (False, True):
        _, summary = sbax.solve(problem, ddlm_options(global_reinit=reinit))
        print(f"ddlm{' + global reinit' if reinit else '                '}: {summary.brief_report()}")
