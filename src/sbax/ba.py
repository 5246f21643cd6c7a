"""Bundle adjustment as a :class:`~sbax.problem.Problem`, built from a :class:`~sbax.io.scene.Scene`.

BAL/Snavely scenes have one parameter group ``cameras [m, 9]`` (ω, t, f, k1, k2) and
``points [n, 3]``; scenes with intrinsics shared across images (COLMAP, libmv) have
``poses [m, 6]``, ``intrinsics [k, p]`` and ``points [n, 3]``. Points are the eliminated
group for the Schur solvers.

Rigs (COLMAP ≥ 3.12): where some frame of a COLMAP scene holds several images (a rig with
several cameras), the pose variables are the frames instead, ``frames [F, 6]``, each frame's
``rig_from_world`` (ω, t, the same rotation parameterisation as ``poses``), and an image's pose
is ``sensor_from_rig ∘ rig_from_world`` (:class:`~sbax.cameras.RigReprojectionError`; the
reference sensor's image has the frame's pose itself). sbax holds ``sensor_from_rig`` fixed (it
does not refine the rig's calibration, which COLMAP can). The residual group, its arguments
(frames, intrinsics, points) and the eliminated points are as for ``poses``, so every linear
solver (sparse and iterative Schur, dense, cg) and every method serves it: lm, dogleg, stba
(frames are the clustered group), ddlm (its rigid descriptor moves a block's frames; the
similarity descriptor is refused in one line, as it would scale ``sensor_from_rig``) and the
first-order ones. Its residuals and Jacobians have a compiled kernel of their own (float64 on
the CPU; torch, vectorised, otherwise). Scenes without such frames (every frame one image, a
legacy model, other formats) are built exactly as before.
``BundleAdjustmentOptions(rigs=False)`` refines every image on its own (such a result cannot be
written back as COLMAP frames). :func:`scene_with_values` of a rig problem gives the scene the
refined frames and the image poses derived from them (``sbax.io.colmap.scene_with_frame_poses``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from sbax.cameras import ReprojectionError, RigReprojectionError, principal_point_columns
from sbax.enums import RotationUpdate as RotationUpdate
from sbax.io.scene import CameraModel, Scene
from sbax.losses import LossFunction, TrivialLoss
from sbax.manifolds import AngleAxisManifold, Euclidean
from sbax.problem import Problem


@dataclass(frozen=True, kw_only=True)
class BundleAdjustmentOptions:
    """How a scene becomes a problem."""

    loss: LossFunction = TrivialLoss()
    rotation_update: RotationUpdate = RotationUpdate.ADDITIVE
    refine_intrinsics: bool = True  # False: 6-dof poses only (the STBA paper's setting)
    refine_principal_point: bool = False  # COLMAP's default
    fixed_cameras: tuple[int, ...] = ()
    fix_points: bool = False
    rigs: bool = True  # a COLMAP frame of several images refined as one pose (see the module docstring)
    dtype: torch.dtype = torch.float64
    device: str | torch.device = "cpu"


def problem_from_scene(scene: Scene, options: BundleAdjustmentOptions | None = None) -> Problem:
    """Builds the BA problem of a scene (values copied, so the scene is not changed; the
    observations, which nothing writes, shared with the scene where the dtype allows)."""
    options = options or BundleAdjustmentOptions()
    dt, dev = options.dtype, options.device

    def tensor(a):  # a copy: the problem's values never share memory with the scene's arrays
        return torch.tensor(np.ascontiguousarray(a), dtype=dt, device=dev)

    problem = Problem()
    manifold = AngleAxisManifold(0) if options.rotation_update == RotationUpdate.MANIFOLD else Euclidean()
    cam_idx = torch.as_tensor(scene.camera_index, dtype=torch.int64, device=dev)
    pt_idx = torch.as_tensor(scene.point_index, dtype=torch.int64, device=dev)
    # The observations are data the solve only reads: the scene's own array where it already has
    # the problem's dtype (no second copy of the largest input array), a converted copy otherwise.
    obs = torch.as_tensor(np.ascontiguousarray(scene.observations), dtype=dt, device=dev)
    merged = (scene.camera_model == CameraModel.SNAVELY and scene.intrinsics.shape[0] == scene.num_cameras
              and np.array_equal(scene.camera_intrinsics_index, np.arange(scene.num_cameras)))
    p = scene.intrinsics.shape[1]
    if merged:
        cams = np.concatenate([scene.rotations, scene.translations, scene.intrinsics], axis=1)
        mask = torch.zeros(cams.shape, dtype=torch.bool, device=dev)
        if not options.refine_intrinsics:
            mask[:, 6:] = True
        if options.fixed_cameras:
            mask[list(options.fixed_cameras)] = True
        problem.add_parameter_group("cameras", tensor(cams), constant_mask=mask if mask.any() else None,
                                    manifold=manifold)
    else:
        frames = rig_frames(scene) if options.rigs else None
        if frames is None:
            poses = np.concatenate([scene.rotations, scene.translations], axis=1)
            fixed = list(options.fixed_cameras)
        else:  # one pose per frame; a fixed image fixes its frame
            poses = np.concatenate([frames.rotations, frames.translations], axis=1)
            fixed = frames.frame_of_image[list(options.fixed_cameras)].tolist()
        mask = torch.zeros(poses.shape, dtype=torch.bool, device=dev)
        if fixed:
            mask[fixed] = True
        problem.add_parameter_group("poses" if frames is None else "frames", tensor(poses),
                                    constant_mask=mask if mask.any() else None, manifold=manifold)
        imask = torch.zeros((scene.intrinsics.shape[0], p), dtype=torch.bool, device=dev)
        if not options.refine_intrinsics:
            imask[:] = True
        elif not options.refine_principal_point:
            imask[:, principal_point_columns(scene.camera_model)] = True
        fixed = scene.extras.get("intrinsics_fixed")  # columns a camera's own model lacks (several COLMAP models)
        if fixed is not None and np.shape(fixed) == tuple(imask.shape):
            imask |= torch.as_tensor(np.asarray(fixed, dtype=bool), device=dev)
        problem.add_parameter_group("intrinsics", tensor(scene.intrinsics),
                                    constant_mask=imask if imask.any() else None)
    problem.add_parameter_group(
        "points", tensor(scene.points),
        constant_mask=torch.ones((scene.num_points, 3), dtype=torch.bool, device=dev) if options.fix_points else None,
    )
    function = ReprojectionError(scene.camera_model, merged_camera=merged)
    if merged:
        problem.add_residual_group("reprojection", function, ["cameras", "points"], [cam_idx, pt_idx], data=obs,
                                   loss=options.loss)
    elif frames is not None:
        # Each observation carries its image's sensor_from_rig (RigReprojectionError's data).
        image = np.asarray(scene.camera_index, dtype=np.int64)
        data = np.concatenate([np.asarray(scene.observations, dtype=np.float64),
                               frames.sensor_rotations.reshape(-1, 9)[image], frames.sensor_translations[image]], 1)
        frame_idx = torch.as_tensor(frames.frame_of_image[image], dtype=torch.int64, device=dev)
        intr_idx = torch.as_tensor(scene.camera_intrinsics_index, dtype=torch.int64, device=dev)[cam_idx]
        problem.add_residual_group("reprojection", RigReprojectionError(scene.camera_model),
                                   ["frames", "intrinsics", "points"], [frame_idx, intr_idx, pt_idx],
                                   data=tensor(data), loss=options.loss)
    else:
        intr_idx = torch.as_tensor(scene.camera_intrinsics_index, dtype=torch.int64, device=dev)[cam_idx]
        problem.add_residual_group(
            "reprojection", function, ["poses", "intrinsics", "points"], [cam_idx, intr_idx, pt_idx], data=obs,
            loss=options.loss
        )
    problem.set_eliminated_group("points")
    return problem


def rig_frames(scene: Scene):
    """The scene's COLMAP frames (:class:`sbax.io.colmap.ImageFrames`) where some frame holds
    several images, else None (the scene is refined image by image, as it always was)."""
    if not (scene.extras.get("colmap_rigs") or scene.extras.get("colmap_frames")):
        return None
    from sbax.io.colmap import image_frames

    frames = image_frames(scene)
    return frames if frames is not None and frames.shares_poses else None


def scene_with_values(scene: Scene, values: dict[str, torch.Tensor]) -> Scene:
    """A copy of ``scene`` holding the parameter values of a solved problem (of a rig problem: the
    frames' ``rig_from_world`` and the image poses derived from them)."""
    to_np = lambda t: t.detach().to("cpu", torch.float64).numpy().copy()  # noqa: E731
    points = to_np(values["points"])
    if "frames" in values:
        from sbax.io.colmap import scene_with_frame_poses

        frames = rig_frames(scene)
        if frames is None or frames.num_frames != values["frames"].shape[0]:
            raise ValueError("these values hold one pose per COLMAP frame, but the scene's frames do not match them")
        poses = to_np(values["frames"])
        moved = replace(scene, intrinsics=to_np(values["intrinsics"]), points=points)
        return scene_with_frame_poses(moved, frames, poses[:, :3], poses[:, 3:6])
    if "cameras" in values:
        cams = to_np(values["cameras"])
        return replace(scene, rotations=cams[:, :3].copy(), translations=cams[:, 3:6].copy(),
                       intrinsics=cams[:, 6:].copy(), points=points, extras=dict(scene.extras))
    poses = to_np(values["poses"])
    return replace(
        scene, rotations=poses[:, :3].copy(), translations=poses[:, 3:6].copy(), intrinsics=to_np(values["intrinsics"]),
        points=points, extras=dict(scene.extras)
    )
