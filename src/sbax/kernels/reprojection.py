"""Numba kernel: reprojection residuals and analytic Jacobian blocks, one observation per
loop iteration, parallel over observations. The same mathematics as ``sbax.cameras``
(Rodrigues rotation with Ceres's small-angle branch, Brown distortion on the general nine
intrinsics); ``tests/test_jacobians.py`` holds the two equal."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from sbax.kernels.jit import njit

EPS = np.finfo(np.float64).eps


@nb.njit(inline="always")
def _gen(intr, i, off, c):
    return intr[i, off + c] if c >= 0 else 0.0


@nb.njit(inline="always")
def _mul(a, b):
    """Product of row-major 3x3 matrices held as 9-tuples."""
    return (
        a[0] * b[0] + a[1] * b[3] + a[2] * b[6], a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
        a[0] * b[2] + a[1] * b[5] + a[2] * b[8],
        a[3] * b[0] + a[4] * b[3] + a[5] * b[6], a[3] * b[1] + a[4] * b[4] + a[5] * b[7],
        a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
        a[6] * b[0] + a[7] * b[3] + a[8] * b[6], a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
        a[6] * b[2] + a[7] * b[5] + a[8] * b[8],
    )


@nb.njit(inline="always")
def _lin(e, s, a, t, b):
    """e I + s a + t b for 9-tuples."""
    return (
        e + s * a[0] + t * b[0], s * a[1] + t * b[1], s * a[2] + t * b[2],
        s * a[3] + t * b[3], e + s * a[4] + t * b[4], s * a[5] + t * b[5],
        s * a[6] + t * b[6], s * a[7] + t * b[7], e + s * a[8] + t * b[8],
    )


@nb.njit(inline="always")
def _rotation_derivative(w0, w1, w2, theta2, x0, x1, x2):
    """R(ω) and dP/dω = −R [X]× J_r (or −[X]× in the small-angle branch) as 9-tuples, for the
    point X = (x0, x1, x2) rotated by ω (θ² = ‖ω‖²)."""
    if theta2 > EPS:
        theta = math.sqrt(theta2)
        ct, st = math.cos(theta), math.sin(theta)
        Kf = (0.0, -w2, w1, w2, 0.0, -w0, -w1, w0, 0.0)
        K2 = _mul(Kf, Kf)
        sa = st / theta
        ca = (1.0 - ct) / theta2
        if theta2 < 1e-8:
            ja = 0.5 - theta2 / 24.0
            jb = 1.0 / 6.0 - theta2 / 120.0
        else:
            ja = ca
            jb = (theta - st) / (theta2 * theta)
        R = _lin(1.0, sa, Kf, ca, K2)
        Jr = _lin(1.0, -ja, Kf, jb, K2)
        Xs = (0.0, x2, -x1, -x2, 0.0, x0, x1, -x0, 0.0)  # -[X]x
        D = _mul(_mul(R, Xs), Jr)
    else:
        R = (1.0, -w2, w1, w2, 1.0, -w0, -w1, w0, 1.0)
        D = (0.0, x2, -x1, -x2, 0.0, x0, x1, -x0, 0.0)
    return R, D


@nb.njit(inline="always")
def _distorted(P0, P1, P2, sign, k1, k2, k3, p1, p2):
    """A camera-frame point's normalised coordinates (u, v) and their Brown distortion (xd, yd),
    with what the derivatives reuse: (1/z, u, v, u², v², uv, r², the radial factor, xd, yd)."""
    inv_z = 1.0 / P2
    u = sign * P0 * inv_z
    v = sign * P1 * inv_z
    uu, vv, uv = u * u, v * v, u * v
    r2 = uu + vv
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = u * radial + 2.0 * p1 * uv + p2 * (r2 + 2.0 * uu)
    yd = v * radial + 2.0 * p2 * uv + p1 * (r2 + 2.0 * vv)
    return inv_z, u, v, uu, vv, uv, r2, radial, xd, yd


@nb.njit(inline="always")
def _projection_derivative(inv_z, u, v, uu, vv, uv, r2, radial, sign, fx, fy, k1, k2, k3, p1, p2):
    """The predicted pixel's derivative with respect to the camera-frame point, [2, 3] row-major,
    from :func:`_distorted`'s values."""
    dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
    dxd_du = radial + 2.0 * uu * dradial + 2.0 * p1 * v + 6.0 * p2 * u
    dxd_dv = 2.0 * uv * dradial + 2.0 * p1 * u + 2.0 * p2 * v
    dyd_du = 2.0 * uv * dradial + 2.0 * p2 * v + 2.0 * p1 * u
    dyd_dv = radial + 2.0 * vv * dradial + 2.0 * p2 * u + 6.0 * p1 * v
    s_z = sign * inv_z
    return (fx * dxd_du * s_z, fx * dxd_dv * s_z, fx * (dxd_du * (-u * inv_z) + dxd_dv * (-v * inv_z)),
            fy * dyd_du * s_z, fy * dyd_dv * s_z, fy * (dyd_du * (-u * inv_z) + dyd_dv * (-v * inv_z)))


@nb.njit(inline="always")
def _rotated(w0, w1, w2, x0, x1, x2):
    """(θ², R(ω) X): Rodrigues' rotation of X by ω, with Ceres's first-order branch below θ² = eps."""
    theta2 = w0 * w0 + w1 * w1 + w2 * w2
    if theta2 > EPS:
        theta = math.sqrt(theta2)
        ct, st = math.cos(theta), math.sin(theta)
        a0, a1, a2 = w0 / theta, w1 / theta, w2 / theta
        cr0 = a1 * x2 - a2 * x1
        cr1 = a2 * x0 - a0 * x2
        cr2 = a0 * x1 - a1 * x0
        tmp = (a0 * x0 + a1 * x1 + a2 * x2) * (1.0 - ct)
        return theta2, x0 * ct + cr0 * st + a0 * tmp, x1 * ct + cr1 * st + a1 * tmp, x2 * ct + cr2 * st + a2 * tmp
    return theta2, x0 + (w1 * x2 - w2 * x1), x1 + (w2 * x0 - w0 * x2), x2 + (w0 * x1 - w1 * x0)


@nb.njit(inline="always")
def _reprojection_row(i, a, b, c_, o, pose, pose_off, intr, intr_off, X, obs, gen_to_model, sign, want_jac,
                      r_out, jpose_out, jpose_off, jintr_out, jintr_off, num_intr, jpt_out):
    """Observation ``obs[o]`` of pose row a, intrinsics row b and point row c_: its residual into
    row i of ``r_out`` and, with want_jac, its Jacobian blocks into row i of the blocks' arrays
    (:func:`reprojection_kernel` writes row i = o of the whole arrays; :func:`reprojection_gradient`
    row 0 of a scratch row that it multiplies into the gradient)."""
    fx = _gen(intr, b, intr_off, gen_to_model[0])
    fy = _gen(intr, b, intr_off, gen_to_model[1])
    cx = _gen(intr, b, intr_off, gen_to_model[2])
    cy = _gen(intr, b, intr_off, gen_to_model[3])
    k1 = _gen(intr, b, intr_off, gen_to_model[4])
    k2 = _gen(intr, b, intr_off, gen_to_model[5])
    k3 = _gen(intr, b, intr_off, gen_to_model[6])
    p1 = _gen(intr, b, intr_off, gen_to_model[7])
    p2 = _gen(intr, b, intr_off, gen_to_model[8])
    w0, w1, w2 = pose[a, pose_off], pose[a, pose_off + 1], pose[a, pose_off + 2]
    x0, x1, x2 = X[c_, 0], X[c_, 1], X[c_, 2]
    theta2, P0, P1, P2 = _rotated(w0, w1, w2, x0, x1, x2)
    P0 += pose[a, pose_off + 3]
    P1 += pose[a, pose_off + 4]
    P2 += pose[a, pose_off + 5]
    inv_z, u, v, uu, vv, uv, r2, radial, xd, yd = _distorted(P0, P1, P2, sign, k1, k2, k3, p1, p2)
    r_out[i, 0] = fx * xd + cx - obs[o, 0]
    r_out[i, 1] = fy * yd + cy - obs[o, 1]
    if not want_jac:
        return
    A00, A01, A02, A10, A11, A12 = _projection_derivative(inv_z, u, v, uu, vv, uv, r2, radial, sign, fx, fy,
                                                          k1, k2, k3, p1, p2)  # dpred/dP [2, 3]
    R, D = _rotation_derivative(w0, w1, w2, theta2, x0, x1, x2)
    for c in range(3):
        jpose_out[i, 0, jpose_off + c] = A00 * D[c] + A01 * D[3 + c] + A02 * D[6 + c]
        jpose_out[i, 1, jpose_off + c] = A10 * D[c] + A11 * D[3 + c] + A12 * D[6 + c]
        jpt_out[i, 0, c] = A00 * R[c] + A01 * R[3 + c] + A02 * R[6 + c]
        jpt_out[i, 1, c] = A10 * R[c] + A11 * R[3 + c] + A12 * R[6 + c]
    jpose_out[i, 0, jpose_off + 3] = A00
    jpose_out[i, 0, jpose_off + 4] = A01
    jpose_out[i, 0, jpose_off + 5] = A02
    jpose_out[i, 1, jpose_off + 3] = A10
    jpose_out[i, 1, jpose_off + 4] = A11
    jpose_out[i, 1, jpose_off + 5] = A12
    r4 = r2 * r2
    gx = (xd, 0.0, 1.0, 0.0, fx * u * r2, fx * u * r4, fx * u * r4 * r2, fx * 2.0 * uv, fx * (r2 + 2.0 * uu))
    gy = (0.0, yd, 0.0, 1.0, fy * v * r2, fy * v * r4, fy * v * r4 * r2, fy * (r2 + 2.0 * vv), fy * 2.0 * uv)
    for c in range(num_intr):
        jintr_out[i, 0, jintr_off + c] = 0.0
        jintr_out[i, 1, jintr_off + c] = 0.0
    for k in range(9):
        c = gen_to_model[k]
        if c >= 0:
            jintr_out[i, 0, jintr_off + c] += gx[k]
            jintr_out[i, 1, jintr_off + c] += gy[k]


@njit(fastmath=False, parallel=True)
def reprojection_kernel(pose, pose_idx, pose_off, intr, intr_idx, intr_off, X, point_idx, obs, gen_to_model, sign,
                        want_jac, r_out, jpose_out, jpose_off, jintr_out, jintr_off, num_intr, jpt_out):
    """Residual i uses pose row ``pose_idx[i]`` (ω at columns pose_off..+2, t at pose_off+3..+5),
    intrinsics row ``intr_idx[i]`` (columns intr_off..), point row ``point_idx[i]`` and ``obs [q, 2]``;
    gen_to_model [9] maps the general intrinsics to the model's columns (-1: absent, value 0).
    The tables are read in place, so nothing is gathered per residual.

    Writes r_out [q, 2] and, with want_jac, the pose block at columns jpose_off..+5 of jpose_out,
    the intrinsics block at jintr_off.. of jintr_out (these may be the same [q, 2, 6 + p] array)
    and jpt_out [q, 2, 3].
    """
    q = obs.shape[0]
    for i in nb.prange(q):
        _reprojection_row(i, pose_idx[i], intr_idx[i], point_idx[i], i, pose, pose_off, intr, intr_off, X, obs,
                          gen_to_model, sign, want_jac, r_out, jpose_out, jpose_off, jintr_out, jintr_off, num_intr,
                          jpt_out)


@njit(fastmath=False, parallel=True)
def reprojection_gradient(pose, pose_idx, pose_off, intr, intr_idx, intr_off, X, point_idx, obs, gen_to_model, sign,
                          num_intr, g_pose, g_pose_off, g_intr, g_intr_off, g_pt, num_chunks):
    """Jᵀ r of :func:`reprojection_kernel`'s residuals and blocks, added into the gradient tables
    without storing the blocks: each observation's blocks go to a scratch row and are multiplied into
    the gradient at once. Observations are split into ``num_chunks`` ranges, each summing into its own
    copy of the tables (``g_pose`` [poses, ·] at columns g_pose_off..+5, ``g_intr`` at g_intr_off..,
    ``g_pt`` [points, 3]; the pose and intrinsics tables may be one array), added to the given tables
    in chunk order at the end: the same sums for a given chunk count, run after run. Returns ½ Σ ‖r‖²
    (each chunk's sum in order, then the chunks')."""
    q = obs.shape[0]
    parts_pose = np.zeros((num_chunks, g_pose.shape[0], g_pose.shape[1]))
    parts_intr = np.zeros((num_chunks, g_intr.shape[0], g_intr.shape[1]))
    parts_pt = np.zeros((num_chunks, g_pt.shape[0], 3))
    costs = np.zeros(num_chunks)
    for c in nb.prange(num_chunks):
        r = np.empty((1, 2))
        jpose = np.empty((1, 2, 6))
        jintr = np.empty((1, 2, max(num_intr, 1)))
        jpt = np.empty((1, 2, 3))
        gp, gi, gx = parts_pose[c], parts_intr[c], parts_pt[c]
        total = 0.0
        for o in range((q * c) // num_chunks, (q * (c + 1)) // num_chunks):
            a, b, k = pose_idx[o], intr_idx[o], point_idx[o]
            _reprojection_row(0, a, b, k, o, pose, pose_off, intr, intr_off, X, obs, gen_to_model, sign, True,
                              r, jpose, 0, jintr, 0, num_intr, jpt)
            r0, r1 = r[0, 0], r[0, 1]
            total += r0 * r0 + r1 * r1
            for d in range(6):
                gp[a, g_pose_off + d] += jpose[0, 0, d] * r0 + jpose[0, 1, d] * r1
            for d in range(num_intr):
                gi[b, g_intr_off + d] += jintr[0, 0, d] * r0 + jintr[0, 1, d] * r1
            for d in range(3):
                gx[k, d] += jpt[0, 0, d] * r0 + jpt[0, 1, d] * r1
        costs[c] = total
    cost = 0.0
    for c in range(num_chunks):
        g_pose += parts_pose[c]
        g_intr += parts_intr[c]
        g_pt += parts_pt[c]
        cost += costs[c]
    return 0.5 * cost


@njit(fastmath=False, parallel=True)
def rig_reprojection_kernel(frame, frame_idx, intr, intr_idx, X, point_idx, data, gen_to_model, sign, want_jac,
                            r_out, jframe_out, jintr_out, num_intr, jpt_out):
    """:class:`sbax.cameras.RigReprojectionError`: as :func:`reprojection_kernel` with the frame's
    pose ``frame [F, 6]`` followed by each observation's fixed sensor_from_rig, ``data [q, 14]`` =
    (x, y, R_s row-major, t_s): P = R_s (R(ω) X + t) + t_s. The Jacobians chain through R_s:
    with A = ∂pred/∂P, B = A R_s gives the frame block (B ∂(R(ω)X)/∂ω, B) and the point's, B R(ω).

    Writes r_out [q, 2] and, with want_jac, jframe_out [q, 2, 6], jintr_out [q, 2, p], jpt_out [q, 2, 3].
    """
    q = data.shape[0]
    for i in nb.prange(q):
        a = frame_idx[i]
        b = intr_idx[i]
        c_ = point_idx[i]
        fx = _gen(intr, b, 0, gen_to_model[0])
        fy = _gen(intr, b, 0, gen_to_model[1])
        cx = _gen(intr, b, 0, gen_to_model[2])
        cy = _gen(intr, b, 0, gen_to_model[3])
        k1 = _gen(intr, b, 0, gen_to_model[4])
        k2 = _gen(intr, b, 0, gen_to_model[5])
        k3 = _gen(intr, b, 0, gen_to_model[6])
        p1 = _gen(intr, b, 0, gen_to_model[7])
        p2 = _gen(intr, b, 0, gen_to_model[8])
        w0, w1, w2 = frame[a, 0], frame[a, 1], frame[a, 2]
        x0, x1, x2 = X[c_, 0], X[c_, 1], X[c_, 2]
        theta2, Q0, Q1, Q2 = _rotated(w0, w1, w2, x0, x1, x2)
        Q0 += frame[a, 3]
        Q1 += frame[a, 4]
        Q2 += frame[a, 5]
        S = (data[i, 2], data[i, 3], data[i, 4], data[i, 5], data[i, 6], data[i, 7], data[i, 8], data[i, 9],
             data[i, 10])
        P0 = S[0] * Q0 + S[1] * Q1 + S[2] * Q2 + data[i, 11]
        P1 = S[3] * Q0 + S[4] * Q1 + S[5] * Q2 + data[i, 12]
        P2 = S[6] * Q0 + S[7] * Q1 + S[8] * Q2 + data[i, 13]
        inv_z, u, v, uu, vv, uv, r2, radial, xd, yd = _distorted(P0, P1, P2, sign, k1, k2, k3, p1, p2)
        r_out[i, 0] = fx * xd + cx - data[i, 0]
        r_out[i, 1] = fy * yd + cy - data[i, 1]
        if not want_jac:
            continue
        A00, A01, A02, A10, A11, A12 = _projection_derivative(inv_z, u, v, uu, vv, uv, r2, radial, sign, fx, fy,
                                                              k1, k2, k3, p1, p2)
        # B = A R_s: the derivative with respect to the point in the rig's frame.
        B00 = A00 * S[0] + A01 * S[3] + A02 * S[6]
        B01 = A00 * S[1] + A01 * S[4] + A02 * S[7]
        B02 = A00 * S[2] + A01 * S[5] + A02 * S[8]
        B10 = A10 * S[0] + A11 * S[3] + A12 * S[6]
        B11 = A10 * S[1] + A11 * S[4] + A12 * S[7]
        B12 = A10 * S[2] + A11 * S[5] + A12 * S[8]
        R, D = _rotation_derivative(w0, w1, w2, theta2, x0, x1, x2)
        for c in range(3):
            jframe_out[i, 0, c] = B00 * D[c] + B01 * D[3 + c] + B02 * D[6 + c]
            jframe_out[i, 1, c] = B10 * D[c] + B11 * D[3 + c] + B12 * D[6 + c]
            jpt_out[i, 0, c] = B00 * R[c] + B01 * R[3 + c] + B02 * R[6 + c]
            jpt_out[i, 1, c] = B10 * R[c] + B11 * R[3 + c] + B12 * R[6 + c]
        jframe_out[i, 0, 3] = B00
        jframe_out[i, 0, 4] = B01
        jframe_out[i, 0, 5] = B02
        jframe_out[i, 1, 3] = B10
        jframe_out[i, 1, 4] = B11
        jframe_out[i, 1, 5] = B12
        r4 = r2 * r2
        gx = (xd, 0.0, 1.0, 0.0, fx * u * r2, fx * u * r4, fx * u * r4 * r2, fx * 2.0 * uv, fx * (r2 + 2.0 * uu))
        gy = (0.0, yd, 0.0, 1.0, fy * v * r2, fy * v * r4, fy * v * r4 * r2, fy * (r2 + 2.0 * vv), fy * 2.0 * uv)
        for c in range(num_intr):
            jintr_out[i, 0, c] = 0.0
            jintr_out[i, 1, c] = 0.0
        for k in range(9):
            c = gen_to_model[k]
            if c >= 0:
                jintr_out[i, 0, c] += gx[k]
                jintr_out[i, 1, c] += gy[k]
