"""Camera models: batched reprojection residuals with analytic Jacobians.

Every model is one projection written once: a point X goes to the camera frame
P = R(ω) X + t, then to normalised coordinates (u, v) = s (P_x, P_y) / P_z with s = −1 for
the Snavely/BAL camera (which looks down −z) and s = +1 for COLMAP and libmv, then through
the Brown distortion

    ρ = 1 + k1 r² + k2 r⁴ + k3 r⁶,   r² = u² + v²
    x_d = u ρ + 2 p1 u v + p2 (r² + 2u²),   y_d = v ρ + 2 p2 u v + p1 (r² + 2v²)

to the image: (f_x x_d + c_x, f_y y_d + c_y). Each model's intrinsics map linearly onto the
nine general ones g = (f_x, f_y, c_x, c_y, k1, k2, k3, p1, p2) through a fixed 0/1 matrix
``EXPANSION[model]`` (for example SIMPLE_RADIAL's f feeds both f_x and f_y), so the
Jacobian with respect to a model's intrinsics is ∂r/∂g · EXPANSION. The residual is
prediction − observation, as in Ceres's ``SnavelyReprojectionError``.
"""

from __future__ import annotations

import torch

from sbax import kernels
from sbax.io.scene import NUM_INTRINSICS, CameraModel
from sbax.projection import EXPANSION_ROWS as _EXPANSION_ROWS
from sbax.projection import gen_to_model as _gen_to_model
from sbax.projection import model_sign
from sbax.rotation import rotate_point, rotate_point_jacobian, rotation_matrix


def expansion_matrix(model: CameraModel, dtype=torch.float64, device=None) -> torch.Tensor:
    """The [9, p] 0/1 matrix mapping a model's intrinsics to the general nine."""
    M = torch.zeros(9, NUM_INTRINSICS[model], dtype=dtype, device=device)
    for row, cols in enumerate(_EXPANSION_ROWS[model]):
        for col in cols:
            M[row, col] = 1.0
    return M


def principal_point_columns(model: CameraModel) -> list[int]:
    """Columns of the model's intrinsics that are the principal point (fixed by default, as COLMAP)."""
    rows = _EXPANSION_ROWS[model]
    return sorted({c for r in (2, 3) for c in rows[r]})


def distort_and_project(P: torch.Tensor, g: torch.Tensor, sign: float, jacobians: bool):
    """Image prediction from camera-frame points ``P [q, 3]`` and general intrinsics ``g [q, 9]``.

    Returns ``pred [q, 2]`` and, with ``jacobians``, ``dpred_dP [q, 2, 3]`` and
    ``dpred_dg [q, 2, 9]``.
    """
    fx, fy, cx, cy, k1, k2, k3, p1, p2 = g.unbind(-1)
    inv_z = 1.0 / P[:, 2]
    u = sign * P[:, 0] * inv_z
    v = sign * P[:, 1] * inv_z
    uu, vv, uv = u * u, v * v, u * v
    r2 = uu + vv
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * uu)
    yd = v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * vv)
    pred = torch.stack([fx * xd + cx, fy * yd + cy], -1)
    if not jacobians:
        return pred, None, None
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # dρ/d(r²)
    dxd_du = radial + 2.0 * uu * dradial + 2.0 * p1 * v + 6.0 * p2 * u
    dxd_dv = 2.0 * uv * dradial + 2.0 * p1 * u + 2.0 * p2 * v
    dyd_du = 2.0 * uv * dradial + 2.0 * p2 * v + 2.0 * p1 * u
    dyd_dv = radial + 2.0 * vv * dradial + 2.0 * p2 * u + 6.0 * p1 * v
    # d(u, v)/dP = s [[1/z, 0, -x/z²], [0, 1/z, -y/z²]] = [[s/z, 0, -u/z], [0, s/z, -v/z]]
    s_z = sign * inv_z
    zero = torch.zeros_like(u)
    du_dP = torch.stack([s_z, zero, -u * inv_z], -1)
    dv_dP = torch.stack([zero, s_z, -v * inv_z], -1)
    dpx_dP = fx[:, None] * (dxd_du[:, None] * du_dP + dxd_dv[:, None] * dv_dP)
    dpy_dP = fy[:, None] * (dyd_du[:, None] * du_dP + dyd_dv[:, None] * dv_dP)
    dpred_dP = torch.stack([dpx_dP, dpy_dP], 1)
    one = torch.ones_like(u)
    r4 = r2 * r2
    dpx_dg = torch.stack([xd, zero, one, zero, fx * u * r2, fx * u * r4, fx * u * r4 * r2, fx * 2.0 * uv,
                          fx * (r2 + 2.0 * uu)], -1)
    dpy_dg = torch.stack([zero, yd, zero, one, fy * v * r2, fy * v * r4, fy * v * r4 * r2, fy * (r2 + 2.0 * vv),
                          fy * 2.0 * uv], -1)
    return pred, dpred_dP, torch.stack([dpx_dg, dpy_dg], 1)


class ReprojectionError:
    """Residual function ``pred(pose, intrinsics, X) − observed`` for one camera model.

    With ``merged_camera=True`` (BAL) the arguments are ``camera [q, 6 + p]`` (ω, t,
    intrinsics) and ``point [q, 3]``; otherwise ``pose [q, 6]``, ``intrinsics [q, p]`` and
    ``point [q, 3]`` (COLMAP, where images share intrinsics). ``data`` holds the
    observations ``[q, 2]``.

    >>> import torch
    >>> f = ReprojectionError(CameraModel.SNAVELY, merged_camera=True)
    >>> cam = torch.tensor([[0, 0, 0, 0, 0, -10, 500, 0, 0]], dtype=torch.float64)
    >>> point = torch.tensor([[1.0, 2.0, 0.0]], dtype=torch.float64)
    >>> r, _ = f.evaluate([cam, point], torch.zeros(1, 2, dtype=torch.float64))
    >>> r.tolist()
    [[50.0, 100.0]]
    """

    residual_dim = 2

    def __init__(self, model: CameraModel, *, merged_camera: bool):
        self.model = CameraModel(model)
        self.merged_camera = merged_camera
        self.num_intrinsics = NUM_INTRINSICS[self.model]
        self.sign = model_sign(self.model)
        self._expansion: dict[tuple, torch.Tensor] = {}
        if merged_camera:
            self.argument_dims = (6 + self.num_intrinsics, 3)
        else:
            self.argument_dims = (6, self.num_intrinsics, 3)

    def __repr__(self) -> str:
        return f"ReprojectionError({self.model}, merged_camera={self.merged_camera})"

    def _M(self, like: torch.Tensor) -> torch.Tensor:
        key = (like.dtype, like.device)
        if key not in self._expansion:
            self._expansion[key] = expansion_matrix(self.model, like.dtype, like.device)
        return self._expansion[key]

    def _split(self, args):
        if self.merged_camera:
            camera, point = args
            return camera[:, :3], camera[:, 3:6], camera[:, 6:], point
        pose, intrinsics, point = args
        return pose[:, :3], pose[:, 3:6], intrinsics, point

    def residual(self, args, data):
        """Residuals only, written with differentiable torch ops (the autodiff reference)."""
        omega, t, intr, X = self._split(args)
        P = rotate_point(omega, X) + t
        pred, _, _ = distort_and_project(P, intr @ self._M(intr).T, self.sign, False)
        return pred - data

    def evaluate(self, args, data, jacobians: bool = False):
        """Returns ``(residuals [q, 2], jacobians or None)``, one ``[q, 2, d]`` block per argument."""
        if kernels.use_kernels(*args) and all(a.dtype == torch.float64 for a in args):
            q = args[0].shape[0]
            identity = torch.arange(q)
            return self._evaluate_compiled(args, [identity] * len(args), data, jacobians)
        omega, t, intr, X = self._split(args)
        M = self._M(intr)
        if not jacobians:
            P = rotate_point(omega, X) + t
            pred, _, _ = distort_and_project(P, intr @ M.T, self.sign, False)
            return pred - data, None
        R = rotation_matrix(omega)
        P = rotate_point(omega, X) + t
        pred, dP, dg = distort_and_project(P, intr @ M.T, self.sign, True)
        J_omega = dP @ rotate_point_jacobian(omega, X, R)
        J_t = dP
        J_intr = dg @ M
        J_point = dP @ R
        residual = pred - data
        if self.merged_camera:
            return residual, [torch.cat([J_omega, J_t, J_intr], -1), J_point]
        return residual, [torch.cat([J_omega, J_t], -1), J_intr, J_point]

    def _evaluate_compiled(self, tables, indices, data, jacobians, jacobian_dtype=torch.float64):
        """The numba kernel on parameter tables and index arrays (no per-residual gather); it computes in
        float64 and stores the Jacobian blocks in ``jacobian_dtype`` (float32: each entry rounded once)."""
        from sbax.kernels.reprojection import reprojection_kernel

        q = data.shape[0]
        p = self.num_intrinsics
        np_ = lambda a: a.detach().contiguous().numpy()  # noqa: E731
        r = torch.empty(q, 2, dtype=torch.float64)
        rows = q if jacobians else 1
        jpt = torch.empty(rows, 2, 3, dtype=jacobian_dtype)
        if self.merged_camera:
            cam, pt = (np_(t) for t in tables)
            ci, pi = (np_(i) for i in indices)
            jcam = torch.empty(rows, 2, 6 + p, dtype=jacobian_dtype)
            jc = jcam.numpy()
            reprojection_kernel(cam, ci, 0, cam, ci, 6, pt, pi, np_(data), _gen_to_model(self.model), self.sign,
                                jacobians, r.numpy(), jc, 0, jc, 6, p, jpt.numpy())
            return r, ([jcam, jpt] if jacobians else None)
        pose, intr, pt = (np_(t) for t in tables)
        ci, ii, pi = (np_(i) for i in indices)
        jpose = torch.empty(rows, 2, 6, dtype=jacobian_dtype)
        jintr = torch.empty(rows, 2, p, dtype=jacobian_dtype)
        reprojection_kernel(pose, ci, 0, intr, ii, 0, pt, pi, np_(data), _gen_to_model(self.model), self.sign,
                            jacobians, r.numpy(), jpose.numpy(), 0, jintr.numpy(), 0, p, jpt.numpy())
        return r, ([jpose, jintr, jpt] if jacobians else None)

    #: :meth:`evaluate_indexed` takes ``jacobian_dtype``: the blocks written narrower (float32) directly.
    writes_narrow_jacobians = True
    #: The Jacobian blocks returned are new tensors: the evaluator may write into them (zero a held block's columns).
    owns_jacobians = True

    def gradient_indexed(self, tables, indices, data, out, num_chunks: int = 1):
        """Adds Jᵀ r to ``out`` (one float64 NumPy array per argument, shaped as its table) from whole
        parameter tables and index arrays, without storing the Jacobian blocks (the compiled kernel
        :func:`sbax.kernels.reprojection.reprojection_gradient`, in ``num_chunks`` ranges); returns
        ½ Σ ‖r‖², or ``None`` where the kernel cannot serve these tensors (nothing is added then)."""
        if not (kernels.use_kernels(*tables, data) and all(t.dtype == torch.float64 for t in (*tables, data))):
            return None
        from sbax.kernels.reprojection import reprojection_gradient

        np_ = lambda a: a.detach().contiguous().numpy()  # noqa: E731
        p = self.num_intrinsics
        g2m = _gen_to_model(self.model)
        if self.merged_camera:
            cam, pt = (np_(t) for t in tables)
            ci, pi = (np_(i) for i in indices)
            g_cam, g_pt = out
            return reprojection_gradient(cam, ci, 0, cam, ci, 6, pt, pi, np_(data), g2m, self.sign, p,
                                         g_cam, 0, g_cam, 6, g_pt, num_chunks)
        pose, intr, pt = (np_(t) for t in tables)
        ci, ii, pi = (np_(i) for i in indices)
        g_pose, g_intr, g_pt = out
        return reprojection_gradient(pose, ci, 0, intr, ii, 0, pt, pi, np_(data), g2m, self.sign, p,
                                     g_pose, 0, g_intr, 0, g_pt, num_chunks)

    def evaluate_indexed(self, tables, indices, data, jacobians: bool = False, jacobian_dtype=None):
        """Like :meth:`evaluate`, from whole parameter tables and one index array per argument; with
        ``jacobian_dtype`` (float32) the float64 Jacobian blocks are stored rounded to it as they are
        computed (no float64 copy of them).

        Returns ``None`` when the compiled kernel cannot serve these tensors (the caller then gathers
        and calls :meth:`evaluate`)."""
        if not (kernels.use_kernels(*tables) and all(t.dtype == torch.float64 for t in tables)):
            return None
        return self._evaluate_compiled(tables, indices, data, jacobians, jacobian_dtype or torch.float64)


class RigReprojectionError:
    """Residual function ``pred(sensor_from_rig ∘ rig_from_world, intrinsics, X) − observed`` of
    an image taken by one camera of a rig (COLMAP ≥ 3.12's rigs and frames).

    The pose variable is the frame's ``rig_from_world`` (ω, t); the sensor's ``sensor_from_rig``
    (R_s, t_s) is held fixed and travels with each observation. Arguments ``frame [q, 6]``,
    ``intrinsics [q, p]``, ``point [q, 3]``; ``data [q, 14]`` holds the observation (2), R_s
    row-major (9) and t_s (3): the identity and 0 for the rig's reference sensor, whose pose is the
    frame's own (``R_s P + t_s`` is then ``P`` to the bit). With P_r = R(ω) X + t,
    P = R_s P_r + t_s and J_P = ∂pred/∂P (:func:`distort_and_project`), by the chain rule

        ∂r/∂ω = J_P R_s ∂(R(ω) X)/∂ω,   ∂r/∂t = J_P R_s,   ∂r/∂X = J_P R_s R(ω),

    and ∂r/∂intrinsics as :class:`ReprojectionError`. Float64 CPU tensors take the compiled kernel
    (:func:`sbax.kernels.reprojection.rig_reprojection_kernel`, on the tables in place, as
    :class:`ReprojectionError` does); the torch code below is its reference and the other paths.

    >>> import torch
    >>> f = RigReprojectionError(CameraModel.PINHOLE)
    >>> frame = torch.tensor([[0, 0, 0, 0, 0, 10.0]], dtype=torch.float64)
    >>> K = torch.tensor([[100.0, 100.0, 0, 0]], dtype=torch.float64)
    >>> X = torch.tensor([[1.0, 2.0, 0.0]], dtype=torch.float64)
    >>> shift = torch.tensor([[0, 0, *torch.eye(3).flatten().tolist(), 1.0, 0, 0]], dtype=torch.float64)
    >>> f.evaluate([frame, K, X], shift)[0].tolist()  # the sensor 1 to the right of the rig
    [[20.0, 20.0]]
    """

    residual_dim = 2
    DATA_COLUMNS = 14  # observation (2), R_s (9), t_s (3)

    def __init__(self, model: CameraModel):
        self.model = CameraModel(model)
        self.num_intrinsics = NUM_INTRINSICS[self.model]
        self.sign = model_sign(self.model)
        self.argument_dims = (6, self.num_intrinsics, 3)
        self._projection = ReprojectionError(self.model, merged_camera=False)

    def __repr__(self) -> str:
        return f"RigReprojectionError({self.model})"

    @staticmethod
    def _sensor(data: torch.Tensor):
        return data[:, 2:11].reshape(-1, 3, 3), data[:, 11:14]

    def _camera_point(self, omega, t, X, data):
        Rs, ts = self._sensor(data)
        P_rig = rotate_point(omega, X) + t
        return torch.einsum("qij,qj->qi", Rs, P_rig) + ts, Rs

    def residual(self, args, data):
        """Residuals only, written with differentiable torch ops (the autodiff reference)."""
        frame, intr, X = args
        P, _ = self._camera_point(frame[:, :3], frame[:, 3:6], X, data)
        pred, _, _ = distort_and_project(P, intr @ self._projection._M(intr).T, self.sign, False)
        return pred - data[:, :2]

    def evaluate(self, args, data, jacobians: bool = False):
        """Returns ``(residuals [q, 2], jacobians or None)``, one ``[q, 2, d]`` block per argument."""
        if kernels.use_kernels(*args, data) and all(a.dtype == torch.float64 for a in (*args, data)):
            identity = torch.arange(args[0].shape[0])
            return self._evaluate_compiled(args, [identity] * 3, data, jacobians)
        frame, intr, X = args
        omega, t = frame[:, :3], frame[:, 3:6]
        M = self._projection._M(intr)
        P, Rs = self._camera_point(omega, t, X, data)
        pred, dP, dg = distort_and_project(P, intr @ M.T, self.sign, jacobians)
        residual = pred - data[:, :2]
        if not jacobians:
            return residual, None
        R = rotation_matrix(omega)
        dP_rig = dP @ Rs  # [q, 2, 3]: ∂pred/∂P_r
        J_frame = torch.cat([dP_rig @ rotate_point_jacobian(omega, X, R), dP_rig], -1)
        return residual, [J_frame, dg @ M, dP_rig @ R]

    def _evaluate_compiled(self, tables, indices, data, jacobians):
        from sbax.kernels.reprojection import rig_reprojection_kernel

        q = data.shape[0]
        np_ = lambda a: a.detach().contiguous().numpy()  # noqa: E731
        rows = q if jacobians else 1
        r = torch.empty(q, 2, dtype=torch.float64)
        J = [torch.empty(rows, 2, d, dtype=torch.float64) for d in self.argument_dims]
        (frame, intr, X), (fi, ii, pi) = (np_(t) for t in tables), (np_(i) for i in indices)
        rig_reprojection_kernel(frame, fi, intr, ii, X, pi, np_(data), _gen_to_model(self.model), self.sign,
                                jacobians, r.numpy(), J[0].numpy(), J[1].numpy(), self.num_intrinsics, J[2].numpy())
        return r, (J if jacobians else None)

    #: The Jacobian blocks returned are new tensors: the evaluator may write into them.
    owns_jacobians = True

    def evaluate_indexed(self, tables, indices, data, jacobians: bool = False):
        """Like :meth:`evaluate`, from whole parameter tables and one index array per argument;
        ``None`` where the compiled kernel cannot serve these tensors."""
        if not (kernels.use_kernels(*tables, data) and all(t.dtype == torch.float64 for t in (*tables, data))):
            return None
        return self._evaluate_compiled(tables, indices, data, jacobians)
