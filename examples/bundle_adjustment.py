"""Bundle adjustment through sbax's general NLLS API: the BAL camera model written in torch,
Jacobians by the backward Jacobian network. ``python examples/bundle_adjustment.py FILE``, FILE a
BAL problem (``.txt``, ``.bz2``, ``.gz``; e.g. ``problem-49-7776-pre.txt`` of the BAL dataset)."""

import argparse

import torch

import sbax
from sbax.rotation import rotate_point


def reprojection(camera, point, observed):
    """BAL / Snavely: P = R(ω) X + t, p = −P_xy / P_z, r = f (1 + k1 |p|² + k2 |p|⁴) p − observed."""
    P = rotate_point(camera[:, :3], point) + camera[:, 3:6]
    p = -P[:, :2] / P[:, 2:3]
    r2 = (p * p).sum(1, keepdim=True)
    return camera[:, 6:7] * (1 + camera[:, 7:8] * r2 + camera[:, 8:9] * r2 * r2) * p - observed


def build_problem(scene) -> sbax.Problem:
    problem = sbax.Problem()
    cameras = torch.cat([torch.as_tensor(a) for a in (scene.rotations, scene.translations, scene.intrinsics)], 1)
    problem.add_variable("cameras", cameras)
    problem.add_variable("points", torch.as_tensor(scene.points))
    problem.add_residuals(reprojection, [("cameras", scene.camera_index), ("points", scene.point_index)],
                          data=torch.as_tensor(scene.observations), name="reprojection")
    problem.set_eliminated_group("points")  # Schur-eliminate the points, as the built-in BA does
    return problem


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].rstrip(":,"))
    parser.add_argument("file", metavar="FILE", help="a BAL problem, e.g. problem-49-7776-pre.txt")
    args = parser.parse_args(argv)  # no FILE: the usage and exit status 2
    values, summary = sbax.solve(build_problem(sbax.load_scene(args.file)))
    print(summary.brief_report())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
