"""Angle-axis rotations, batched, in torch.

``rotate_point`` follows Ceres's ``AngleAxisRotatePoint`` exactly (Rodrigues' formula, and
the first-order ``X + ω × X`` when θ² ≤ machine epsilon), so costs match Ceres bit for bit
as far as floating point allows. ``rotate_point_jacobian`` is its analytic derivative:
∂(R(ω) X)/∂ω = −R [X]× J_r(ω), with the right Jacobian of SO(3)
J_r(ω) = I − (1 − cos θ)/θ² [ω]× + (θ − sin θ)/θ³ [ω]×² (Taylor-expanded for small θ).
"""

from __future__ import annotations

import numpy as np
import torch

EPS = float(np.finfo(np.float64).eps)


def skew(v: torch.Tensor) -> torch.Tensor:
    """[..., 3] -> [..., 3, 3] cross-product matrices."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


def rotate_point(omega: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """R(ω) X for batches ``omega [..., 3]``, ``X [..., 3]`` (Ceres's AngleAxisRotatePoint)."""
    theta2 = (omega * omega).sum(-1, keepdim=True)
    large = theta2 > EPS
    theta = torch.sqrt(torch.where(large, theta2, torch.ones_like(theta2)))
    c, s = torch.cos(theta), torch.sin(theta)
    w = omega / theta
    w_cross_x = torch.cross(w, X, dim=-1)
    tmp = (w * X).sum(-1, keepdim=True) * (1.0 - c)
    full = X * c + w_cross_x * s + w * tmp
    small = X + torch.cross(omega, X, dim=-1)
    return torch.where(large, full, small)


def rotation_matrix(omega: torch.Tensor) -> torch.Tensor:
    """[..., 3] angle-axis -> [..., 3, 3] rotation matrices (same branches as rotate_point)."""
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(*omega.shape[:-1], 3, 3)
    theta2 = (omega * omega).sum(-1)[..., None, None]
    large = theta2 > EPS
    theta = torch.sqrt(torch.where(large, theta2, torch.ones_like(theta2)))
    K = skew(omega)
    full = eye + torch.sin(theta) / theta * K + (1.0 - torch.cos(theta)) / (theta * theta) * (K @ K)
    return torch.where(large, full, eye + K)


def _jr_coefficients(theta2: torch.Tensor):
    """(1 − cos θ)/θ² and (θ − sin θ)/θ³, accurate for all θ."""
    small = theta2 < 1e-8
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(t2)
    a = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / t2)
    b = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - torch.sin(theta)) / (t2 * theta))
    return a, b


def right_jacobian(omega: torch.Tensor) -> torch.Tensor:
    """J_r(ω) [..., 3, 3]."""
    a, b = _jr_coefficients((omega * omega).sum(-1)[..., None, None])
    K = skew(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye - a * K + b * (K @ K)


def right_jacobian_inverse(omega: torch.Tensor) -> torch.Tensor:
    """J_r(ω)⁻¹ [..., 3, 3] = I + ½[ω]× + (1/θ² − (1 + cos θ)/(2θ sin θ)) [ω]×²."""
    theta2 = (omega * omega).sum(-1)[..., None, None]
    small = theta2 < 1e-8
    t2 = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(t2)
    coef = torch.where(small, 1.0 / 12.0 + theta2 / 720.0,
                       1.0 / t2 - (1.0 + torch.cos(theta)) / (2.0 * theta * torch.sin(theta)))
    K = skew(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + 0.5 * K + coef * (K @ K)


def rotate_point_jacobian(omega: torch.Tensor, X: torch.Tensor, R: torch.Tensor | None = None) -> torch.Tensor:
    """∂(R(ω) X)/∂ω [..., 3, 3], consistent with :func:`rotate_point`'s two branches."""
    if R is None:
        R = rotation_matrix(omega)
    theta2 = (omega * omega).sum(-1)[..., None, None]
    full = -(R @ skew(X)) @ right_jacobian(omega)
    return torch.where(theta2 > EPS, full, -skew(X))


def log_map(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] -> angle-axis [..., 3], robust near 0 and π."""
    Rd = R.detach() if R.requires_grad else R
    cos_theta = torch.clamp((Rd.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = torch.arccos(cos_theta)
    vee = torch.stack([Rd[..., 2, 1] - Rd[..., 1, 2], Rd[..., 0, 2] - Rd[..., 2, 0], Rd[..., 1, 0] - Rd[..., 0, 1]], -1)
    sin_theta = torch.sin(theta)
    small = theta < 1e-6
    near_pi = theta > np.pi - 1e-3
    safe_sin = torch.where(small | near_pi, torch.ones_like(sin_theta), sin_theta)
    scale = torch.where(small, 0.5 + theta**2 / 12.0, theta / (2.0 * safe_sin))
    out = vee * scale[..., None]
    if near_pi.any():
        # θ ≈ π: axis from the largest diagonal of (R + I)/2 = a aᵀ, sign from vee.
        B = (Rd[near_pi] + torch.eye(3, dtype=R.dtype, device=R.device)) / 2.0
        k = B.diagonal(dim1=-2, dim2=-1).argmax(-1)
        col = B[torch.arange(B.shape[0], device=R.device), :, k]
        axis = col / torch.sqrt(torch.clamp(col[torch.arange(B.shape[0]), k], min=1e-300))[..., None]
        axis = axis / axis.norm(dim=-1, keepdim=True)
        sign = torch.sign((axis * vee[near_pi]).sum(-1))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        out[near_pi] = axis * (sign * theta[near_pi])[..., None]
    return out


def compose(omega_a: torch.Tensor, omega_b: torch.Tensor) -> torch.Tensor:
    """Log(Exp(a) Exp(b)), batched."""
    return log_map(rotation_matrix(omega_a) @ rotation_matrix(omega_b))
